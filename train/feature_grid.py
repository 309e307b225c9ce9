"""Learned multi-resolution tri-plane features of the student's path points (K-planes / TensoRF).

The paper's student has to carry all high-frequency texture in its MLP weights, fed by a
positional encoding of the path points. A feature grid stores that detail in a table instead: each
path point p(s_n) = o_s + s_n d_s (model space, rayspace.RaySpace) is normalised by the scene
kind's box to u in [-1, 1]^3 and looked up in three axis-aligned planes per level,

    f_l(u) = P^xy_l(u_x, u_y) * P^xz_l(u_x, u_z) * P^yz_l(u_y, u_z)      ("product", K-planes)
    f_l(u) = P^xy_l(u_x, u_y) + P^xz_l(u_x, u_z) + P^yz_l(u_y, u_z)      ("sum", TensoRF-like)

each P^ab_l a learned [C, r_l, r_l] plane sampled bilinearly (``F.grid_sample``, corners aligned,
border padding: a point outside the box takes the value at the box's edge), r_l = r_0 * 2^l. The
ray's features are the levels' features of all N points, [R, N * L * C], fed to the MLP beside
(what is kept of) the paper's encoding. It stays one network evaluation per ray: the lookups are
a fixed, small cost per point (4 taps x C per plane), and GridSample is a standard ONNX operator
(opset >= 16), so the planes travel in the exported graph as initializers.

Choices, measured on builtin:forward (analytic teacher, 1 thread, shared machine): "sum" beat
"product" (27.4 vs 26.5 dB after 90 s, planes at 20x the MLP's rate) and 50x beat 20x (27.6 dB);
grid features in place of the points' positional encoding beat grid + the full encoding (31.2
vs 29.6 dB after 3 min, D4 W256). Against the main job's grid teacher (32.95 dB), 6 min, D4
W256: the paper's encoding 27.41 dB, planes at N = 8 points without the points' encoding 32.01
dB (1320 vs 1150 steps, one thread each, run side by side). The cost is at inference: onnxruntime's CPU GridSample is a
slow kernel (a 128^2 level took about as long per frame as the whole D4 W256 MLP's GEMMs), so the
exported grid student renders fewer frames per second than the paper's at equal MLP size.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

COMBINES = ("product", "sum")

# Half extents of the box that maps model-space points to [-1, 1]^3, per scene kind. NDC: z is
# -1 + 2 s exactly; x, y of training-like rays stay within about +-1.6 (the frustum plus the pose
# spread; border padding covers the rest). Bounded: pos_scale puts the scene in about [-1, 1]^3.
BOX = {"ndc": (1.6, 1.6, 1.0), "bounded": (1.0, 1.0, 1.0)}

# Which coordinates of u address each plane (width axis, height axis).
PLANE_AXES = ((0, 1), (0, 2), (1, 2))


def sample_planes(planes: Tensor, grid: Tensor, gridsample: bool = False) -> Tensor:
    """Bilinear, corners-aligned, border-padded lookup: planes [B, C, r, r], grid [B, 1, P, 2]
    (x along width, y along height, in [-1, 1]) -> [B, C, P].

    Forward is ``F.grid_sample`` in training and evaluation. Inside an ONNX export it is
    ``gather_planes``, the same numbers as Gathers (faster in onnxruntime's CPU provider), unless
    ``gridsample`` asks for the GridSample node. With a gradient wanted, the backward is ours (_PlaneSample):
    torch's CPU grid_sample backward took 29 ms of a 35 ms forward + backward for 32k points on
    two levels of C = 8 (one thread), most of the grid student's step.
    """
    if torch.onnx.is_in_onnx_export() and not gridsample:
        return gather_planes(planes, grid)
    if torch.is_grad_enabled() and planes.requires_grad:
        return _PlaneSample.apply(planes, grid.detach())
    return F.grid_sample(planes, grid, mode="bilinear", padding_mode="border",
                         align_corners=True)[:, :, 0]


def _taps(coord: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """grid_sample's border + align_corners taps along one axis: coord in [-1, 1] over n texels
    -> (lower texel index [..] long, fraction [..] toward index + 1). Coordinates are clamped
    to the border first, as padding_mode="border" does; the lower index stops at n - 2 so that
    the upper one exists (at the last texel the fraction is then 1: the same value)."""
    pos = torch.clamp((coord + 1.0) * (0.5 * (n - 1)), 0.0, n - 1.0)
    lower = torch.clamp(pos.floor(), max=n - 2)
    return lower.long(), pos - lower


def _corner_weights(fx: Tensor, fy: Tensor, dim: int) -> Tensor:
    """Bilinear weights of the taps (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1),
    stacked along ``dim``: the corner order every lookup here uses."""
    return torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], dim=dim)


def gather_planes(planes: Tensor, grid: Tensor) -> Tensor:
    """``sample_planes`` as four Gathers of texel rows and a weighted sum, [B, C, P].

    The planes are read as channels-last rows [B h w, C] (a constant transpose of the
    parameter), one Gather of [4, B, P] corner indices gives [4, B, P, C], and the weights run
    along P after a transpose to [4, B, C, P]: in onnxruntime an [N, C] * [N, 1] broadcast is
    several times slower per element (measured on the vm grid, grid_teacher.VMGrid). Taps are
    ``_taps``', grid_sample's border + align_corners ones, so the numbers are GridSample's to
    float rounding.
    """
    b, c, h, w = planes.shape
    x0, fx = _taps(grid[:, 0, :, 0], w)                                     # [B, P]
    y0, fy = _taps(grid[:, 0, :, 1], h)
    rows = planes.permute(0, 2, 3, 1).reshape(b * h * w, c)
    corner = (torch.arange(b, device=grid.device) * (h * w))[:, None] + y0 * w + x0
    index = torch.stack([corner, corner + 1, corner + w, corner + w + 1], dim=0)  # [4, B, P]
    weight = _corner_weights(fx, fy, dim=0)
    return (rows[index].permute(0, 1, 3, 2) * weight[:, :, None]).sum(0)


def packed_taps(planes: Tensor) -> Tensor:
    """[B, C, h, w] planes -> [B h w, 4 C] rows: texel (x, y) then its +x, +y and +x+y
    neighbours, so that one Gather of a point's lower-left texel fetches all four bilinear taps.
    The last column and row repeat themselves; ``_taps`` never reads past them (the lower index
    stops at n - 2)."""
    b, c, h, w = planes.shape
    t = planes.permute(0, 2, 3, 1)                                          # [B, h, w, C]
    nx = torch.cat([t[:, :, 1:], t[:, :, -1:]], dim=2)
    ny = torch.cat([t[:, 1:], t[:, -1:]], dim=1)
    nxy = torch.cat([nx[:, 1:], nx[:, -1:]], dim=1)
    return torch.cat([t, nx, ny, nxy], dim=-1).reshape(b * h * w, 4 * c)


def gather_planes_summed(planes: Tensor, u: Tensor) -> Tensor:
    """The "sum" combine of the three planes of a level at points u [P, 3] in [-1, 1], point-major
    [P, C]: the exported form of ``sample_planes`` + sum, for onnxruntime's CPU provider.

    One Gather a plane of the point's packed row (``packed_taps``: four taps of C) gives [P, 12, C];
    one batched MatMul with the [P, 1, 12] bilinear weights sums taps and planes at once. Measured
    against ``gather_planes`` + the transposes the student needs after it (P = 98,304 points, two
    levels of C = 8, 1 thread, AMD EPYC avx2): 59 against 85 ms. Numbers are grid_sample's to
    float rounding (border, corners aligned).
    """
    b, c, h, w = planes.shape
    rows = packed_taps(planes)
    gx = torch.stack([u[:, a] for a, _ in PLANE_AXES], dim=1)              # [P, 3]
    gy = torch.stack([u[:, b_] for _, b_ in PLANE_AXES], dim=1)
    x0, fx = _taps(gx, w)
    y0, fy = _taps(gy, h)
    index = (torch.arange(b, device=u.device) * (h * w))[None, :] + y0 * w + x0     # [P, 3]
    weight = _corner_weights(fx, fy, dim=2)
    taps = rows[index].reshape(-1, 3 * 4, c)                                # [P, 12, C]
    return torch.matmul(weight.reshape(-1, 1, 3 * 4), taps)[:, 0]           # [P, C]


class _PlaneSample(torch.autograd.Function):
    """grid_sample forward; backward scatters the output gradient into the planes' texels with
    one ``index_add_``. No gradient to the sample positions: the
    points come from the rays, which are not optimised."""

    @staticmethod
    def forward(ctx, planes: Tensor, grid: Tensor) -> Tensor:
        ctx.save_for_backward(grid)
        ctx.plane_shape = planes.shape
        return F.grid_sample(planes, grid, mode="bilinear", padding_mode="border",
                             align_corners=True)[:, :, 0]

    @staticmethod
    def backward(ctx, grad: Tensor):
        (grid,) = ctx.saved_tensors
        b, c, h, w = ctx.plane_shape
        x0, fx = _taps(grid[:, 0, :, 0], w)                                 # [B, P]
        y0, fy = _taps(grid[:, 0, :, 1], h)
        base = (torch.arange(b, device=grid.device) * (h * w))[:, None]    # plane offsets
        corner = base + y0 * w + x0                                         # [B, P] lower-left
        # All four taps of all B planes in one index_add_ along the texel axis of a [C, B*h*w]
        # gradient (measured 2.4x faster than the same scatter into channels-last rows).
        index = torch.stack([corner, corner + 1, corner + w, corner + w + 1], dim=1)  # [B,4,P]
        weight = _corner_weights(fx, fy, dim=1)
        g = grad.float().transpose(0, 1)[:, :, None]                        # [C, B, 1, P]
        src = (g * weight[None]).reshape(c, -1)                             # [C, B * 4 * P]
        index = index.reshape(-1)
        out = torch.zeros(c, b * h * w, dtype=torch.float32, device=grid.device)
        out.index_add_(1, index, src)
        return out.view(c, b, h, w).transpose(0, 1).to(grad.dtype), None


class TriPlaneGrid(nn.Module):
    """L levels of three [C, r_l, r_l] feature planes; forward(points [P, 3]) -> [L * C, P].

    Args:
        resolution: r_0, the finest level is r_0 * 2^(levels - 1).
        levels: L.
        channels: C per level.
        box: half extents (3 floats) of the model-space box mapped to [-1, 1]^3.
        combine: "product" or "sum" of the three planes (see the module docstring).
    """

    def __init__(self, resolution: int, levels: int, channels: int,
                 box: tuple[float, float, float], combine: str = "product") -> None:
        super().__init__()
        if combine not in COMBINES:
            raise ValueError(f"grid combine must be one of {COMBINES}, got {combine!r}")
        self.combine = combine
        self.channels = int(channels)
        # How an ONNX export reads the planes: Gathers (default, faster on onnxruntime's CPU
        # provider) or the GridSample node (nerdf-export --plane-lookup gridsample).
        self.export_gridsample = False
        self.resolutions = [int(resolution) * 2 ** level for level in range(levels)]
        self.inv_box = tuple(1.0 / float(b) for b in box)  # Python floats: graph constants
        # Product: values near 1 so that the product of three starts near 1 (no plane's gradient
        # vanishes at init, as in K-planes); sum: near 0, the MLP sees small features at first.
        self.planes = nn.ParameterList()
        for r in self.resolutions:
            if combine == "product":
                init = 1.0 + 0.1 * (2.0 * torch.rand(3, channels, r, r) - 1.0)
            else:
                init = 0.1 * (2.0 * torch.rand(3, channels, r, r) - 1.0)
            self.planes.append(nn.Parameter(init))

    @property
    def out_channels(self) -> int:
        """Features per point: L * C."""
        return len(self.resolutions) * self.channels

    def forward(self, points: Tensor) -> Tensor:
        """Channel-major features of model-space points.

        Args:
            points: [P, 3] model-space points (any finite values; outside the box: border).
        Returns:
            [L * C, P]: rows l * C .. l * C + C - 1 are level l's combined plane features.
        """
        u = self._normalised(points)
        # One grid_sample call per level samples all three planes: batch = plane.
        grid = torch.stack([torch.stack([u[a], u[b]], dim=-1) for a, b in PLANE_AXES])  # [3, P, 2]
        grid = grid[:, None]                                                           # [3,1,P,2]
        out = []
        for plane in self.planes:
            f = sample_planes(plane, grid, self.export_gridsample)                     # [3, C, P]
            out.append(f[0] * f[1] * f[2] if self.combine == "product" else f[0] + f[1] + f[2])
        return torch.cat(out, dim=0)

    def point_major(self, points: Tensor) -> Tensor:
        """The same features as ``forward``, point-major [P, L * C] (row p is point p's levels):
        what the first layer reads, with no transpose between. Exported "sum" grids take
        ``gather_planes_summed``; anything else transposes ``forward``."""
        if not (torch.onnx.is_in_onnx_export() and self.combine == "sum"
                and not self.export_gridsample):
            return self.forward(points).t()
        u = torch.stack(self._normalised(points), dim=-1)
        return torch.cat([gather_planes_summed(plane, u) for plane in self.planes], dim=-1)

    def _normalised(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Model-space points [P, 3] -> their coordinates in the box, u_x, u_y, u_z [P] each."""
        x, y, z = points.unbind(-1)
        return x * self.inv_box[0], y * self.inv_box[1], z * self.inv_box[2]

    def macs_per_point(self) -> int:
        """Multiply-adds of one point: 4 bilinear taps x C per plane, 3 planes, and the combine
        (2 C per level), for every level; the tap weights (a few per point) are ignored."""
        return len(self.resolutions) * (3 * 4 * self.channels + 2 * self.channels)
