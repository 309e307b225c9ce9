"""A factorised feature-grid radiance field (TensoRF "VM" style) that trains fast on a CPU.

The field lives in model space (``rayspace.RaySpace``): for NDC scenes a box around NDC [-1, 1]^3,
for bounded scenes the pos_scale-normalised box. A point x (normalised to [-1, 1]^3 by the box)
has features from three plane/line pairs,

    f_c(x) = P^xy_c(x, y) L^z_c(z)  (+)  P^xz_c(x, z) L^y_c(y)  (+)  P^yz_c(y, z) L^x_c(x)

(bilinear planes, linear lines; channels-last tables looked up with ``F.embedding_bag``).
Density is softplus(sum of the density features + shift) * scale (per model-space unit length);
colour is a small head on a linear
projection of the appearance features: a 2-layer MLP with the encoded view direction, or
spherical-harmonic coefficients. Forward-facing scenes spend most components on the xy (image)
plane, as TensoRF does for LLFF.

Speed on a CPU comes from doing less work per ray, not from faster kernels:
- an occupancy grid (updated from the density during training) skips density lookups in empty
  space;
- colour is evaluated only at the ``colour_samples`` highest-weight samples of each ray (or, with
  colour_samples = 0, wherever a weight exceeds ``app_threshold``);
- the grid starts coarse and is upsampled a few times (coarse-to-fine), so early steps are cheap
  and the geometry settles before fine detail is fitted.

The view direction given to the colour head is the unit ray direction in the loaded world frame.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from nerdf.runtime.contract import SceneInfo
from nerdf.train import compositing as comp
from nerdf.train.encoding import positional_encoding, spherical_harmonics
from nerdf.train.rayspace import RaySpace
from nerdf.train.teachers import (
    TeacherError,
    TeacherRender,
    interval_edges,
    interval_lengths,
    render_in_chunks,
    sample_s,
)

# (plane axes, line axis) of the three VM pairs; axis 0 = x, 1 = y, 2 = z.
PAIRS = (((0, 1), 2), ((0, 2), 1), ((1, 2), 0))

DEFAULTS: dict[str, Any] = {
    "type": "grid",
    "arch": "vm",
    "box": None,               # half extents in model space; None: per scene kind (below)
    "res": None,               # current grid resolution [rx, ry, rz]; None: res_init
    "res_init": None,          # None: per scene kind
    "res_final": None,
    "n_density": [16, 4, 4],   # components per pair (xy, xz, yz)
    "n_app": [48, 12, 12],
    "app_dim": 27,
    "head": "mlp",             # "mlp" | "sh"
    "mlp_width": 64,
    "view_pe": 2,              # octaves of the view-direction encoding ("mlp" head)
    "feat_pe": 0,              # octaves of the appearance-feature encoding ("mlp" head)
    "sh_degrees": 3,           # "sh" head: degrees 0..sh_degrees-1 (app_dim = 3 * sh_degrees^2)
    "density_shift": -5.0,     # initial density ~0.17 per unit (softplus tail below: slow start)
    "density_scale": 25.0,
    "init_std": 0.1,
    "n_samples": 64,           # samples per ray in s (training and rendering; training may raise it)
    "occ_res": [128, 128, 128],
    "occ_threshold": 1e-4,     # alpha over one sample step below which a cell counts as empty
    "app_threshold": 1e-4,     # compositing weight below which colour is not evaluated
    "colour_samples": 12,      # > 0: colour only at the top-k weights of each ray (see forward)
}

SCENE_DEFAULTS = {
    # NDC rays of LLFF-like captures leave [-1, 1]^2 at the image borders of off-centre views
    # (measured on horns: up to |x|, |y| ~ 1.6), so the box is wider than the NDC cube in x, y.
    # The final 576 x 576: horns at 30 CPU-minutes 26.80 dB on two seeds against 26.64 / 26.66
    # at 448 (512: 26.76, 640: 26.66, fewer steps); a short budget wants a coarser grid (the main
    # job keeps 448: app/main_job.NDC_SHORT_BUDGET_GRID). BENCHMARKS.md issue 21.
    "ndc": {"box": [1.6, 1.6, 1.0], "res_init": [128, 128, 64], "res_final": [576, 576, 224]},
    "bounded": {"box": [1.0, 1.0, 1.0], "res_init": [96, 96, 96], "res_final": [256, 256, 256]},
}


def grid_config(scene: SceneInfo, **overrides) -> dict[str, Any]:
    """The full plain-dict config for a scene: DEFAULTS, then per-kind defaults, then overrides."""
    cfg = copy.deepcopy(DEFAULTS)
    for key, value in SCENE_DEFAULTS[scene.kind].items():
        cfg[key] = list(value)
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise TeacherError(f"grid teacher config: unknown keys {sorted(unknown)}")
    cfg.update(copy.deepcopy(overrides))
    if cfg["res"] is None:
        cfg["res"] = list(cfg["res_init"])
    return cfg


def _check_config(cfg: dict[str, Any]) -> None:
    where = "grid teacher config"
    if cfg.get("arch") != "vm":
        raise TeacherError(f"{where}: arch must be 'vm', got {cfg.get('arch')!r}")
    if cfg.get("head") not in ("mlp", "sh"):
        raise TeacherError(f"{where}: head must be 'mlp' or 'sh', got {cfg.get('head')!r}")
    for key in ("box", "res", "occ_res"):
        value = cfg.get(key)
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise TeacherError(f"{where}: {key} must be a list of 3 numbers, got {value!r}")
    for key in ("n_density", "n_app"):
        value = cfg.get(key)
        if not isinstance(value, (list, tuple)) or len(value) != 3 or min(value) < 1:
            raise TeacherError(f"{where}: {key} must be 3 positive component counts, got {value!r}")
    if min(cfg["res"]) < 2 or min(cfg["occ_res"]) < 1 or int(cfg["n_samples"]) < 1:
        raise TeacherError(f"{where}: res must be >= 2, occ_res >= 1 and n_samples >= 1")
    init, final = cfg.get("res_init"), cfg.get("res_final")
    if init is not None and final is not None and (len(final) != 3 or any(
            int(f) < int(i) for i, f in zip(init, final))):
        raise TeacherError(f"{where}: res_final {list(final)} must be 3 sizes, none below "
                           f"res_init {list(init)} (the grid is only ever upsampled)")
    if cfg["head"] == "sh" and cfg["app_dim"] != 3 * cfg["sh_degrees"] ** 2:
        raise TeacherError(f"{where}: the sh head needs app_dim = 3 * sh_degrees^2 "
                           f"({3 * cfg['sh_degrees'] ** 2}), got {cfg['app_dim']}")


class _Interpolate(torch.autograd.Function):
    """out[n] = sum_k w[n, k] table[ind[n, k]] for a channels-last table [rows, C].

    Forward is one ``F.embedding_bag``; backward scatters with ``index_add_`` per corner. Both
    touch C contiguous floats per corner, which on a CPU is several times faster than
    ``F.grid_sample`` on a channels-first grid (measured: 4x for C = 48 with horns' rays). No
    gradient flows to the weights (sample positions are not optimised).
    """

    @staticmethod
    def forward(ctx, table: Tensor, ind: Tensor, w: Tensor) -> Tensor:
        ctx.save_for_backward(ind, w)
        ctx.rows = table.shape[0]
        return F.embedding_bag(ind, table, per_sample_weights=w, mode="sum")

    @staticmethod
    def backward(ctx, grad: Tensor):
        ind, w = ctx.saved_tensors
        out = torch.zeros(ctx.rows, grad.shape[1], dtype=grad.dtype, device=grad.device)
        for k in range(ind.shape[1]):
            out.index_add_(0, ind[:, k], grad * w[:, k:k + 1])
        return out, None, None


def linear_corners(x: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Grid coordinate x in [-1, 1] over n nodes (corners aligned) -> (i0 [N], i0 + 1, frac [N])."""
    u = (x + 1.0) * (0.5 * (n - 1))
    i0 = torch.clamp(u.floor(), 0, n - 2)
    return i0.long(), i0.long() + 1, u - i0


def _bilinear(table: Tensor, width: int, height: int, x: Tensor, y: Tensor) -> Tensor:
    """Bilinear lookup in a [height * width, C] row-major table at x (along width), y in [-1, 1]."""
    x0, x1, fx = linear_corners(x, width)
    y0, y1, fy = linear_corners(y, height)
    ind = torch.stack([y0 * width + x0, y0 * width + x1, y1 * width + x0, y1 * width + x1], 1)
    w = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return weighted_rows(table, ind, w)


def _linear(table: Tensor, n: int, z: Tensor) -> Tensor:
    z0, z1, fz = linear_corners(z, n)
    return weighted_rows(table, torch.stack([z0, z1], 1), torch.stack([1 - fz, fz], 1))


def weighted_rows(table: Tensor, ind: Tensor, w: Tensor) -> Tensor:
    """sum_k w[n, k] table[ind[n, k]]: [rows, C], [N, k] long, [N, k] -> [N, C].

    One ``F.embedding_bag`` (``_Interpolate``), in training and rendering. Exported graphs read
    their tables their own way (``VMGrid._forward_channels_first``, ``DensityVolume.forward``):
    embedding_bag would export as a Loop.
    """
    return _Interpolate.apply(table, ind, w)


class VMGrid(nn.Module):
    """Three plane/line pairs with C_k components each; features [N, sum C_k] of points in [-1,1]^3.

    Planes are channels-last parameters [H, W, C] (H along the plane's second axis), lines [n, C].
    Used by the grid teacher and, copied from it, by the student's teacher-feature grid
    (train/teacher_features.py).
    """

    def __init__(self, res: list[int], comps: list[int], std: float, generator=None) -> None:
        super().__init__()
        self.planes = nn.ParameterList()
        self.lines = nn.ParameterList()
        for k, ((a, b), c_axis) in enumerate(PAIRS):
            c = int(comps[k])
            plane = std * torch.randn(res[b], res[a], c, generator=generator)
            self.planes.append(nn.Parameter(plane))
            self.lines.append(nn.Parameter(std * torch.randn(res[c_axis], c, generator=generator)))

    def forward(self, x: Tensor, sum_all: bool = False) -> Tensor:
        """x [N, 3] in [-1, 1] -> [N, sum C] features (or [N] their sum when sum_all)."""
        if torch.onnx.is_in_onnx_export():
            return self._forward_channels_first(x, sum_all)
        out = []
        for k, ((a, b), c_axis) in enumerate(PAIRS):
            plane, line = self.planes[k], self.lines[k]
            h, w, c = plane.shape
            p = _bilinear(plane.view(h * w, c), w, h, x[:, a], x[:, b])
            out.append(p * _linear(line, line.shape[0], x[:, c_axis]))        # [N, C_k]
        if sum_all:
            return sum(o.sum(-1) for o in out)
        return torch.cat(out, dim=-1)

    @torch.no_grad()
    def sum_on_xy_nodes(self, u_z: float) -> Tensor:
        """``forward(x, sum_all=True)`` at every (x, y) node of the xy plane at height u_z in
        [-1, 1], as [Y, X] (row y, column x; nodes at linspace(-1, 1) of each axis).

        On the nodes each plane-line pair is an outer product, so this is three small matrix
        products (O(X Y C)) instead of interpolating X Y points one by one: the density
        integral's bake (train/density_integral.py) evaluates about 500 such planes."""
        z = torch.tensor([float(u_z)])
        (p_xy, l_z), (p_xz, l_y), (p_yz, l_x) = zip(self.planes, self.lines)

        def at_z(table: Tensor) -> Tensor:   # linear along the first axis, at u_z
            z0, z1, fz = linear_corners(z, table.shape[0])
            return table[z0[0]] * (1.0 - fz[0]) + table[z1[0]] * fz[0]

        return (p_xy @ at_z(l_z)                  # [Y, X, C0] . [C0]
                + l_y @ at_z(p_xz).t()            # [Y, C1] x [C1, X]
                + at_z(p_yz) @ l_x.t())           # [Y, C2] x [C2, X]

    def _forward_channels_first(self, x: Tensor, sum_all: bool) -> Tensor:
        """``forward`` as the exported graph computes it, the same numbers. The corners are one
        Gather of rows each table ([k, N] indices -> [k, N, C]), turned channels-first
        ([k, C, N]) so that the weights [k, 1, N] and the plane-line product run along N: in
        onnxruntime an [N, C] * [N, 1] broadcast was 3-5x slower per element, and a Gather along
        a table's second axis 10x slower (measured, a vm student's frame at 128x96, 1 thread)."""
        out = []
        for k, ((a, b), c_axis) in enumerate(PAIRS):
            plane, line = self.planes[k], self.lines[k]
            h, w, c = plane.shape
            x0, x1, fx = linear_corners(x[:, a], w)
            y0, y1, fy = linear_corners(x[:, b], h)
            ind = torch.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1], 0)
            wts = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 0)
            p = (plane.reshape(h * w, c)[ind].transpose(1, 2) * wts[:, None]).sum(0)   # [C, N]
            z0, z1, fz = linear_corners(x[:, c_axis], line.shape[0])
            rows = line[torch.stack([z0, z1], 0)].transpose(1, 2)                  # [2, C, N]
            out.append(p * (rows * torch.stack([1 - fz, fz], 0)[:, None]).sum(0))  # [C_k, N]
        if sum_all:
            return sum(o.sum(0) for o in out)
        return torch.cat(out, dim=0).t()

    @torch.no_grad()
    def resized(self, res: list[int]) -> None:
        """Resample planes and lines to a new resolution (bilinear/linear, corners aligned)."""
        for k, ((a, b), c_axis) in enumerate(PAIRS):
            p = self.planes[k].data.permute(2, 0, 1)[None]
            p = F.interpolate(p, size=(res[b], res[a]), mode="bilinear", align_corners=True)
            self.planes[k] = nn.Parameter(p[0].permute(1, 2, 0).contiguous())
            l = self.lines[k].data.t()[None, :, :, None]
            l = F.interpolate(l, size=(res[c_axis], 1), mode="bilinear", align_corners=True)
            self.lines[k] = nn.Parameter(l[0, :, :, 0].t().contiguous())

    def tv(self) -> Tensor:
        """Mean squared difference of neighbouring plane texels (smoothness prior)."""
        total = 0.0
        for p in self.planes:
            total = total + (p[1:] - p[:-1]).pow(2).mean() + (p[:, 1:] - p[:, :-1]).pow(2).mean()
        return total / len(self.planes)

    @torch.no_grad()
    def add_tv_grad(self, weight: float) -> None:
        """Add weight * d tv() / d plane to each plane's .grad, in closed form.

        For D = p[1:] - p[:-1] (n values), d mean(D^2) / dp is +2D/n on p[1:] and -2D/n on
        p[:-1] (the same along the other axis). Written in place, this is a few passes over each
        plane instead of autograd's graph of plane-sized temporaries: on horns' final 448^2 grids
        (16 M numbers) the prior took a third of the teacher's step through autograd.
        """
        scale = 2.0 * float(weight) / len(self.planes)
        for p in self.planes:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            for axis in (0, 1):
                n = p.shape[axis]
                diff = p.narrow(axis, 1, n - 1) - p.narrow(axis, 0, n - 1)
                diff.mul_(scale / diff.numel())
                p.grad.narrow(axis, 1, n - 1).add_(diff)
                p.grad.narrow(axis, 0, n - 1).sub_(diff)


def distortion_loss(weights: Tensor, s: Tensor) -> Tensor:
    """Mean over rays of the weight-distortion prior (mip-NeRF 360) on the intervals of s:

        sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 ds_i,   m = interval midpoints,

    in O(M) per ray with prefix sums. Small when each ray's weight is one compact peak, which is
    what lets top-k colour and occupancy skipping do less work. Args: weights, s [R, M].
    """
    edges = interval_edges(s)
    mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    ds = edges[:, 1:] - edges[:, :-1]
    w_before = comp.exclusive_cumsum(weights)
    wm_before = comp.exclusive_cumsum(weights * mid)
    cross = 2.0 * (weights * (mid * w_before - wm_before)).sum(-1)
    return (cross + (weights.pow(2) * ds).sum(-1) / 3.0).mean()


class GridTeacher(nn.Module):
    """Grid radiance field in model space. ``render`` follows the Teacher protocol.

    Args:
        config: plain dict (see DEFAULTS / ``grid_config``); missing keys take per-scene defaults.
        scene: SceneInfo of the loaded frame.
        seed: initialisation seed.
    """

    def __init__(self, config: dict[str, Any], scene: SceneInfo, seed: int = 0) -> None:
        super().__init__()
        cfg = grid_config(scene, **{k: v for k, v in config.items() if k in DEFAULTS})
        _check_config(cfg)
        self.config = cfg
        self.scene = scene
        self.rayspace = RaySpace(scene)
        gen = torch.Generator().manual_seed(int(seed))
        res = [int(r) for r in cfg["res"]]
        self.density = VMGrid(res, cfg["n_density"], cfg["init_std"], gen)
        self.app = VMGrid(res, cfg["n_app"], cfg["init_std"], gen)
        n_app = sum(cfg["n_app"])
        self.basis = nn.Linear(n_app, cfg["app_dim"], bias=False)
        if cfg["head"] == "mlp":
            in_dim = cfg["app_dim"] * (1 + 2 * cfg["feat_pe"]) + 3 * (1 + 2 * cfg["view_pe"])
            w = int(cfg["mlp_width"])
            self.head = nn.Sequential(nn.Linear(in_dim, w), nn.ReLU(inplace=True),
                                      nn.Linear(w, w), nn.ReLU(inplace=True), nn.Linear(w, 3))
            nn.init.constant_(self.head[-1].bias, 0.0)
        else:
            self.head = nn.Identity()
        self.register_buffer("box", torch.tensor(cfg["box"], dtype=torch.float32))
        self.register_buffer("occupancy", torch.ones(*reversed([int(r) for r in cfg["occ_res"]]),
                                                     dtype=torch.bool))
        self.register_buffer("background", torch.tensor(scene.background, dtype=torch.float32),
                             persistent=False)

    # ------------------------------------------------------------------------------------------
    # The field

    def set_render_samples(self, n_samples: int) -> None:
        self.config["n_samples"] = int(n_samples)

    def normalise(self, x_model: Tensor) -> Tensor:
        """Model-space points [N, 3] -> grid coordinates in [-1, 1] (inside the box)."""
        return x_model / self.box

    def _sigma(self, xn: Tensor) -> Tensor:
        raw = self.density(xn, sum_all=True)
        return F.softplus(raw + self.config["density_shift"]) * self.config["density_scale"]

    def _colour(self, xn: Tensor, dirs: Tensor) -> Tensor:
        feat = self.basis(self.app(xn))
        cfg = self.config
        if cfg["head"] == "sh":
            sh = spherical_harmonics(dirs, cfg["sh_degrees"])                  # [N, L^2]
            coeffs = feat.view(feat.shape[0], 3, -1)
            return torch.sigmoid((coeffs * sh[:, None, :]).sum(-1))
        parts = [positional_encoding(feat, cfg["feat_pe"]) if cfg["feat_pe"] else feat,
                 positional_encoding(dirs, cfg["view_pe"])]
        return torch.sigmoid(self.head(torch.cat(parts, dim=-1)))

    def occupied(self, xn: Tensor) -> Tensor:
        """Occupancy of grid points xn [N, 3] in [-1, 1] (nearest cell). Returns bool [N]."""
        occ = self.occupancy
        size = torch.tensor([occ.shape[2], occ.shape[1], occ.shape[0]], device=xn.device)
        idx = ((xn + 1.0) * 0.5 * size).long()
        idx = torch.minimum(torch.clamp(idx, min=0), size - 1)
        flat = (idx[:, 2] * occ.shape[1] + idx[:, 1]) * occ.shape[2] + idx[:, 0]
        return occ.reshape(-1)[flat]

    def query(self, x_model: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        """Density (per model-space unit length) and colour at model-space points.

        Args:
            x_model: [N, 3]; d: [N, 3] ray directions in the loaded world frame (normalised here).
        Returns:
            sigma [N] (0 outside the box), rgb [N, 3].
        """
        xn = self.normalise(x_model)
        inside = (xn.abs() <= 1.0).all(-1)
        dirs = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sigma = torch.where(inside, self._sigma(xn.clamp(-1, 1)), torch.zeros_like(xn[:, 0]))
        return sigma, self._colour(xn.clamp(-1, 1), dirs)

    # ------------------------------------------------------------------------------------------
    # Rendering

    def forward(self, rays_o: Tensor, rays_d: Tensor, stratified: bool = False,
                generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Render world rays [R, 3] with M = config["n_samples"] samples in s.

        Returns dict: rgb [R, 3], depth [R], opacity [R], s [R, M], sigma_s [R, M] (density per
        unit s), weights [R, M], n_density / n_colour (how many samples were evaluated).
        """
        r, m = rays_o.shape[0], int(self.config["n_samples"])
        o_s, d_s = self.rayspace(rays_o, rays_d)
        s = sample_s(r, m, stratified, generator, device=rays_o.device, dtype=rays_o.dtype)
        ds = interval_lengths(s)
        d_norm = d_s.norm(dim=-1, keepdim=True)
        xn = self.normalise(o_s[:, None, :] + s[..., None] * d_s[:, None, :]).reshape(-1, 3)
        with torch.no_grad():
            keep = (xn.abs() <= 1.0).all(-1)
            keep &= self.occupied(xn)
            idx = keep.nonzero().squeeze(1)
        sigma = torch.zeros(r * m, device=xn.device, dtype=xn.dtype)
        if idx.numel():
            sigma = sigma.index_put((idx,), self._sigma(xn[idx]))
        sigma_s = sigma.view(r, m) * d_norm                                    # per unit s
        weights = comp.compositing_weights(sigma_s, ds)
        t = self.rayspace.t_of_s(rays_o, rays_d, s)
        dirs = rays_d / rays_d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        k = int(self.config["colour_samples"])
        if 0 < k < m:
            colour, n_colour = self._colour_top_k(weights, xn, dirs, k)
        else:
            colour, n_colour = self._colour_threshold(weights, xn, dirs)
        opacity = weights.sum(-1)
        depth = (weights * t).sum(-1) + (1.0 - opacity) * self.rayspace.t_background(rays_o)[:, 0]
        return {"rgb": colour, "depth": depth, "opacity": opacity, "s": s, "sigma_s": sigma_s,
                "weights": weights, "n_density": idx.numel(), "n_colour": n_colour}

    def _colour_threshold(self, weights: Tensor, xn: Tensor, dirs: Tensor) -> tuple[Tensor, int]:
        """Exact compositing, colour evaluated where the weight exceeds app_threshold."""
        r, m = weights.shape
        with torch.no_grad():
            cidx = (weights.reshape(-1) > self.config["app_threshold"]).nonzero().squeeze(1)
        rgb = torch.zeros(r * m, 3, device=xn.device, dtype=xn.dtype)
        if cidx.numel():
            ray_of = torch.div(cidx, m, rounding_mode="floor")
            rgb = rgb.index_put((cidx,), self._colour(xn[cidx].clamp(-1.0, 1.0), dirs[ray_of]))
        zeros = torch.zeros_like(weights)
        colour, _, _ = comp.composite(weights, rgb.view(r, m, 3), zeros, self.background,
                                      zeros[:, :1])
        return colour, int(cidx.numel())

    def _colour_top_k(self, weights: Tensor, xn: Tensor, dirs: Tensor, k: int
                      ) -> tuple[Tensor, int]:
        """Colour at the k highest-weight samples of each ray; the remaining weight takes their
        (detached) weighted mean colour. Exact when a ray's weight sits in <= k samples, which is
        what a trained field looks like; bounds the colour work per ray while the field is still
        fog (every sample weighted) early in training."""
        r, m = weights.shape
        with torch.no_grad():
            top = torch.topk(weights, k, dim=-1, sorted=False).indices                 # [R, k]
            flat = (top + torch.arange(r, device=top.device)[:, None] * m).reshape(-1)
        w_top = torch.gather(weights, 1, top)                                          # [R, k]
        c_top = self._colour(xn[flat].clamp(-1.0, 1.0), dirs.repeat_interleave(k, 0)).view(r, k, 3)
        w_sum = w_top.sum(-1, keepdim=True)
        mean = ((w_top[..., None] * c_top).sum(1) / w_sum.clamp_min(1e-10)).detach()
        rest = weights.sum(-1, keepdim=True) - w_sum
        colour = (w_top[..., None] * c_top).sum(1) + rest * mean \
            + (1.0 - weights.sum(-1, keepdim=True)) * self.background
        return colour, r * k

    @torch.no_grad()
    def render(self, rays_o: Tensor, rays_d: Tensor, chunk: int = 8192) -> TeacherRender:
        """Teacher protocol: bin-centre samples, no gradients, chunked. World rays [R, 3]."""
        return render_in_chunks(self.forward, rays_o, rays_d, chunk)

    # ------------------------------------------------------------------------------------------
    # Training-time structure changes

    def grid_parameters(self) -> list[nn.Parameter]:
        return list(self.density.parameters()) + list(self.app.parameters())

    def network_parameters(self) -> list[nn.Parameter]:
        return list(self.basis.parameters()) + list(self.head.parameters())

    def tv_loss(self) -> tuple[Tensor, Tensor]:
        return self.density.tv(), self.app.tv()

    def add_tv_grad(self, density_weight: float, app_weight: float) -> None:
        """The TV prior's gradient added after backward (VMGrid.add_tv_grad): what
        ``density_weight * tv_d + app_weight * tv_a`` in the loss would give, cheaper."""
        if density_weight:
            self.density.add_tv_grad(density_weight)
        if app_weight:
            self.app.add_tv_grad(app_weight)

    @torch.no_grad()
    def upsample(self, res: list[int]) -> None:
        """Resample the grids to res [rx, ry, rz] (the optimiser must be rebuilt afterwards)."""
        res = [int(v) for v in res]
        self.density.resized(res)
        self.app.resized(res)
        self.config["res"] = res

    @torch.no_grad()
    def update_occupancy(self, step_length: float | None = None, chunk: int = 65536) -> float:
        """Recompute the occupancy grid from the density at cell centres, dilated by one cell.

        A cell is occupied when alpha = 1 - exp(-sigma * step) exceeds occ_threshold, with step the
        typical sample spacing in model space (default: box z-extent / n_samples). Cells keep
        their previous emptiness only through the density itself, so a cell can re-open if the
        density there grows again. Returns the occupied fraction.
        """
        occ = self.occupancy
        gz, gy, gx = occ.shape
        if step_length is None:
            step_length = 2.0 * float(self.box[2]) / int(self.config["n_samples"])
        axes = [(torch.arange(n, dtype=torch.float32) + 0.5) / n * 2.0 - 1.0 for n in (gz, gy, gx)]
        zz, yy, xx = torch.meshgrid(*axes, indexing="ij")
        pts = torch.stack([xx, yy, zz], dim=-1).reshape(-1, 3)
        sigma = torch.cat([self._sigma(pts[i:i + chunk]) for i in range(0, pts.shape[0], chunk)])
        alpha = 1.0 - torch.exp(-sigma * step_length)
        mask = (alpha > self.config["occ_threshold"]).float().view(1, 1, gz, gy, gx)
        mask = F.max_pool3d(mask, kernel_size=3, stride=1, padding=1)[0, 0] > 0
        self.occupancy.copy_(mask)
        return float(mask.float().mean())

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
