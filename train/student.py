"""The NeRDF student (distribution head) and the NeLF baseline (rgb head).

    world ray --RaySpace--> model-space ray --encode_rays--> [R, 1135] --MLP--> head
                                            `--TriPlaneGrid at the N path points--> [R, N L C]
                                               (optional, grid="planes"; concatenated before the MLP)
    fourier head: 8K numbers = 2K Fourier coefficients for density and for each colour channel,
                  decoded on S bin centres and volume-composited (one network evaluation per ray).
    rgb head:     3 numbers through a sigmoid (R2L-style light field), identical encoding and MLP.

The module's forward is exactly what nerdf-export puts into the ONNX graph.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from nerdf.runtime.contract import SceneInfo
from nerdf.train import compositing as comp
from nerdf.train.encoding import (
    COMPONENTS,
    encode_rays,
    encoding_dim,
    parse_components,
    stratified_s,
)
from nerdf.train.feature_grid import BOX, COMBINES, TriPlaneGrid
from nerdf.train.rayspace import RaySpace
from nerdf.train.teacher_features import DEFAULT_VM_POINT_SAMPLES, TeacherFieldGrid, check_vm_config

GRIDS = ("none", "planes", "vm")


# The path points and encoded components that go with each kind of student, written once: the
# paper's (16 points with their positional encoding) and the planes student's (8 points whose
# plane features replace that encoding; measured best at equal time, BENCHMARKS.md issue 12).
ENCODING_DEFAULTS = {
    "none": {"n_points": 16, "encoding": "origin,direction,points"},
    "planes": {"n_points": 8, "encoding": "origin,direction"},
    # vm (surface features): many points find thin surfaces; only the 24-component density
    # tables are read at every point (teacher_features.default_vm_student: fewer, as segments of
    # the integrated density, on forward-facing captures).
    "vm": {"n_points": DEFAULT_VM_POINT_SAMPLES, "encoding": "origin,direction"},
}


# The grid's learning rate as a multiple of the MLP's, per kind of grid: planes start random and
# need a high rate; a vm copy of the teacher is best left as it is (frozen 23.90 dB in 8 min on
# horns, fine-tuned at 1x 23.84, at 10x 23.21 after 30 min: the tables drift; BENCHMARKS.md
# issue 21). "none" has no grid; its value is never used.
GRID_LR_SCALES = {"none": 50.0, "planes": 50.0, "vm": 0.0}


@dataclass
class StudentConfig:
    """Plain-typed student configuration, stored in checkpoints as a dict."""

    head: str = "fourier"          # "fourier" (NeRDF) or "rgb" (NeLF baseline)
    depth: int = 8                 # number of hidden layers D
    width: int = 384               # hidden width W
    n_fourier: int = 12            # K
    n_points: int = 16             # N path points in the encoding
    n_samples: int = 64            # S rendering samples
    pe_freqs: int = 10             # positional-encoding octaves L
    sh_degrees: int = 8            # SH degrees 0 .. sh_degrees-1 (64 coefficients)
    density_activation: str = "softplus"
    encoding: str = ",".join(COMPONENTS)   # encoded components (paper Table 7 ablates them)
    # Learned feature planes at the path points (train/feature_grid.py); "none": the paper's
    # student. The defaults keep checkpoints written before these fields loading unchanged.
    grid: str = "none"             # "none" or "planes"
    grid_res: int = 64             # coarsest plane resolution r_0
    grid_levels: int = 2           # L levels, r_l = grid_res * 2^l
    grid_channels: int = 8         # C features per level
    grid_combine: str = "sum"      # "sum" or "product" (K-planes) of the three planes
    grid_lr_scale: float = 50.0    # the planes' learning rate as a multiple of the MLP's
    # grid="vm": the teacher's own factorised grid (train/teacher_features.py), its plain-dict
    # config (resolution, components, box, density activation) copied from the teacher.
    vm: dict | None = None
    # One evaluation per upsample x upsample block of pixels, upsampled in the graph
    # (train/upsampler.py); 1: one evaluation per pixel.
    upsample: int = 1
    upsample_channels: int = 24
    # {"channels", "resolution", "planes"} of the frame's texture read at every pixel
    # (train/frame_texture.py); None: the upsampler sees only the blocks' maps.
    upsample_texture: dict | None = None
    # > 0: the frame's pixels shaded with the baked slab colours of this many slabs a block
    # (a vm grid with slab colours; train/upsampler.slab_shading); 0: the blocks' colour only.
    upsample_shading_slabs: int = 0

    def __post_init__(self) -> None:
        if self.head not in ("fourier", "rgb"):
            raise ValueError(f"student head must be 'fourier' or 'rgb', got {self.head!r}")
        for key in ("depth", "width", "n_fourier", "n_points", "n_samples", "sh_degrees"):
            if int(getattr(self, key)) < 1:
                raise ValueError(f"student {key} must be >= 1, got {getattr(self, key)}")
        if self.pe_freqs < 0:
            raise ValueError("student pe_freqs must be >= 0")
        if self.grid not in GRIDS:
            raise ValueError(f"student grid must be one of {GRIDS}, got {self.grid!r}")
        if self.grid_combine not in COMBINES:
            raise ValueError(f"student grid_combine must be one of {COMBINES}, "
                             f"got {self.grid_combine!r}")
        for key, low in (("grid_res", 2), ("grid_levels", 1), ("grid_channels", 1)):
            if int(getattr(self, key)) < low:
                raise ValueError(f"student {key} must be >= {low}, got {getattr(self, key)}")
        if self.grid == "vm":
            check_vm_config(self.vm)
            segments = self.vm.get("density_integral")
            if segments is not None and segments != self.n_points:
                raise ValueError(f"student vm density_integral has {segments} segments but the "
                                 f"student reads {self.n_points} path points (n_points)")
        if not self.grid_lr_scale >= 0:
            raise ValueError(f"student grid_lr_scale must be >= 0 (0: a frozen grid), got "
                             f"{self.grid_lr_scale}")
        if int(self.upsample_shading_slabs) < 0:
            raise ValueError(f"student upsample_shading_slabs must be >= 0, got "
                             f"{self.upsample_shading_slabs}")
        if self.upsample_shading_slabs and not (self.grid == "vm" and isinstance(self.vm, dict)
                                                and self.vm.get("slab_colour_view")):
            raise ValueError("student upsample_shading_slabs shades pixels with baked slab "
                             "colours: it needs a vm grid with slab_colour_view")
        if int(self.upsample) < 1 or int(self.upsample_channels) < 1:
            raise ValueError(f"student upsample and upsample_channels must be >= 1, got "
                             f"{self.upsample} and {self.upsample_channels}")
        self.encoding = ",".join(parse_components(self.encoding))

    @property
    def components(self) -> tuple[str, ...]:
        return parse_components(self.encoding)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "StudentConfig":
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})

    @property
    def n_outputs(self) -> int:
        return 8 * self.n_fourier if self.head == "fourier" else 3


class ResidualMLP(nn.Module):
    """h0 = relu(W_in x); h_{i+1} = h_i + relu(W_i h_i) for D-1 hidden layers; y = W_out h."""

    def __init__(self, in_dim: int, width: int, depth: int, out_dim: int) -> None:
        super().__init__()
        self.inp = nn.Linear(in_dim, width)
        self.hidden = nn.ModuleList(nn.Linear(width, width) for _ in range(depth - 1))
        self.out = nn.Linear(width, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        h = torch.relu(self.inp(x))
        for layer in self.hidden:
            h = h + torch.relu(layer(h))
        return self.out(h)


class Student(nn.Module):
    """NeRDF / NeLF student. forward(rays_o [R,3], rays_d [R,3]) -> dict of rgb, depth, opacity."""

    def __init__(self, config: StudentConfig, scene: SceneInfo) -> None:
        super().__init__()
        self.config = config
        self.scene = scene
        self.rayspace = RaySpace(scene)
        self.grid = None
        if config.grid == "planes":
            self.grid = TriPlaneGrid(config.grid_res, config.grid_levels, config.grid_channels,
                                     BOX[scene.kind], config.grid_combine)
        elif config.grid == "vm":
            self.grid = TeacherFieldGrid(config.vm)
        if self.grid is not None and config.grid_lr_scale == 0:
            # A frozen grid (a vm copy of the teacher used as it is): no gradient is computed
            # for its tables at all (measured 1.4x faster steps, D8 W384, 16 points).
            self.grid.requires_grad_(False)
        in_dim = self.in_dim()
        self.mlp = ResidualMLP(in_dim, config.width, config.depth, config.n_outputs)
        self.upsampler = None
        if config.upsample > 1:
            from nerdf.train.upsampler import Upsampler
            self.upsampler = Upsampler(config.upsample, config.upsample_channels, scene.near,
                                       scene.far, config.upsample_texture,
                                       config.upsample_shading_slabs)
        if getattr(self.grid, "head", None) is not None:
            self._start_from_prior()
        self.register_buffer("background", torch.tensor(scene.background, dtype=torch.float32),
                             persistent=False)
        s = comp.bin_centres(config.n_samples)
        self.register_buffer("render_s", s, persistent=False)
        self.register_buffer("render_basis", comp.fourier_basis(s, config.n_fourier),
                             persistent=False)

    def encode(self, rays_o: Tensor, rays_d: Tensor, jitter: bool = False,
               generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """(features [R, F], o_s, d_s); see ``encode_with_prior``."""
        features, o_s, d_s, _ = self.encode_with_prior(rays_o, rays_d, jitter, generator)
        return features, o_s, d_s

    def has_slab_colour(self) -> bool:
        """Whether the grid bakes the slabs' colours (a frame model can shade pixels with them)."""
        return getattr(self.grid, "slab_colour_view", None) is not None

    def encode_with_prior(self, rays_o: Tensor, rays_d: Tensor, jitter: bool = False,
                          generator: torch.Generator | None = None
                          ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Returns (features [R, F], o_s, d_s), F = in_dim().

        Features: the paper's encoding (encoding.encode_rays, its configured components), then,
        with a grid, the N path points' plane features as [R, N * L * C] (point-major: column
        n * L * C + j is feature j of p(s_n)). The grid sees the same (jittered) s_n as the
        encoding. The fourth value is the colour prior [R, 3] of a vm grid with
        ``features: surface`` (the teacher's colour logits at the expected surface), else None.
        """
        features, o_s, d_s, prior, _ = self._encode(rays_o, rays_d, jitter, generator)
        return features, o_s, d_s, prior

    def _encode(self, rays_o: Tensor, rays_d: Tensor, jitter: bool,
                generator: torch.Generator | None
                ) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
        """``encode_with_prior`` and, with slab colours, {"slab_weights": the segments' weights
        [R, S]} (where a frame model's pixels look for their slabs), else None."""
        o_s, d_s = self.rayspace(rays_o, rays_d)
        s_points = stratified_s(rays_o.shape[0], self.config.n_points, jitter, generator,
                                device=rays_o.device, dtype=rays_o.dtype)
        features = encode_rays(o_s, d_s, s_points, self.config.pe_freqs, self.config.sh_degrees,
                               self.config.components)
        if self.grid is None:
            return features, o_s, d_s, None, None
        # Lookups and planes in float32 whatever the autocast: the MLP casts its input itself.
        with torch.autocast(rays_o.device.type, enabled=False):
            if self.has_slab_colour():
                ray, prior, weights = self.grid.slab_ray_features(o_s, d_s, self.background)
                extras = {"slab_weights": weights}
                return torch.cat([features.float(), ray], dim=-1), o_s, d_s, prior, extras
            if getattr(self.grid, "composite", False):   # vm grid, one feature row a ray
                dirs = rays_d / torch.clamp(rays_d.norm(dim=-1, keepdim=True), min=1e-12)
                ray, prior = self.grid.ray_features(o_s, d_s, s_points, dirs,
                                                    self.background)          # [R, F]
                return torch.cat([features.float(), ray], dim=-1), o_s, d_s, prior, None
            n_rays = o_s.shape[0]
            if torch.onnx.is_in_onnx_export() and hasattr(self.grid, "point_major"):
                # Ray-major points [R, N, 3], point-major features [R N, LC]: the first layer's
                # input rows come out of the lookup as they are (the same columns as below).
                points = o_s[:, None] + s_points[:, :, None] * d_s[:, None]     # [R, N, 3]
                grid = self.grid.point_major(points.reshape(-1, 3)).reshape(n_rays, -1)
                return torch.cat([features.float(), grid], dim=-1), o_s, d_s, None, None
            points = o_s[None] + s_points.t()[:, :, None] * d_s[None]          # [N, R, 3]
            grid = self.grid(points.reshape(-1, 3))                             # [LC, N*R]
            # [LC, N, R] -> [N, LC, R] -> [N*LC, R]: channel-major like encode_rays' blocks,
            # so one concatenation of long rows and a transposed view feed the first layer.
            grid = grid.reshape(-1, self.config.n_points, n_rays).transpose(0, 1)
            grid = grid.reshape(-1, n_rays)
            features = torch.cat([features.t().float(), grid], dim=0).t()
        return features, o_s, d_s, None, None

    def in_dim(self) -> int:
        """Width of the MLP input: the paper's encoding plus N * L * C grid features."""
        c = self.config
        dim = encoding_dim(c.pe_freqs, c.sh_degrees, c.n_points, c.components)
        if self.grid is not None:
            dim += (self.grid.ray_channels(c.n_points) if hasattr(self.grid, "ray_channels")
                    else c.n_points * self.grid.out_channels)
        return dim

    def forward(self, rays_o: Tensor, rays_d: Tensor, jitter: bool = False,
                generator: torch.Generator | None = None) -> dict[str, Tensor]:
        features, o_s, d_s, prior, extras = self._encode(rays_o, rays_d, jitter, generator)
        raw = self.mlp(features).float()
        if prior is not None:
            # The teacher's colour of the ray's surface is where the colour starts: added to the
            # colour logits (NeLF) or to the constant term of each colour series (NeRDF).
            raw = raw + self._prior_offset(prior.float())
        extra = extras or {}
        if self.config.head == "rgb":
            rgb = torch.sigmoid(raw.float())
            ones = torch.ones_like(rgb[:, 0])
            return {"rgb": rgb, "depth": torch.zeros_like(ones), "opacity": ones, **extra}
        coeffs = raw.float().reshape(raw.shape[0], 4, 2 * self.config.n_fourier)
        # Decoding and compositing stay in float32 even when the MLP runs under bf16 autocast.
        with torch.autocast(rays_o.device.type, enabled=False):
            out = self.render_coefficients(coeffs, rays_o, rays_d, d_s)
        out["coeffs"] = coeffs
        out.update(extra)
        return out

    @torch.no_grad()
    def _start_from_prior(self) -> None:
        """With a colour prior the student's first render is the teacher's colour: the output
        layer starts small (the MLP adds corrections) and, for NeRDF, with a constant density
        high enough that a ray is opaque (softplus(3) ~ 3 per unit s; NDC rays span |d_s| ~ 2),
        so the colour is not diluted by the background before the geometry is learned."""
        self.mlp.out.weight.mul_(0.01)
        self.mlp.out.bias.zero_()
        if self.config.head == "fourier":
            self.mlp.out.bias[0] = 3.0

    def _prior_offset(self, prior: Tensor) -> Tensor:
        """[R, 3] colour logits -> [R, n_outputs] added to the MLP's raw output."""
        if self.config.head == "rgb":
            return prior
        two_k = 2 * self.config.n_fourier
        zeros = torch.zeros_like(prior[:, :1]).expand(-1, two_k - 1)
        parts = [torch.zeros_like(prior[:, :1]).expand(-1, two_k)]       # density: no prior
        for c in range(3):   # basis 0 is cos(0) = 1: the series' constant term
            parts += [prior[:, c:c + 1], zeros]
        return torch.cat(parts, dim=-1)

    def render_coefficients(self, coeffs: Tensor, rays_o: Tensor, rays_d: Tensor, d_s: Tensor
                            ) -> dict[str, Tensor]:
        """Decode [R, 4, 2K] coefficients on the S bin centres and composite."""
        values = comp.decode_series(coeffs, self.render_basis)                 # [R, 4, S]
        sigma = comp.density_activation(values[:, 0], self.config.density_activation)
        colour = torch.sigmoid(values[:, 1:])                                  # [R, 3, S]
        delta = torch.sqrt((d_s * d_s).sum(-1, keepdim=True)) / self.config.n_samples
        weights = comp.compositing_weights(sigma, delta)
        t = self.rayspace.t_of_s(rays_o, rays_d, self.render_s)
        rgb = comp.composite_channels(weights, colour, self.background)
        depth, opacity = comp.composite_depth(weights, t, self.rayspace.t_background(rays_o))
        return {"rgb": rgb, "depth": depth, "opacity": opacity, "weights": weights}

    def density_at(self, coeffs: Tensor, s: Tensor) -> Tensor:
        """Student density decoded at arbitrary positions s [R, M] (the teacher's samples).

        One [R, 2K] x [2K, M] product when the rays share their positions (measured: the VDC's
        forward 29 -> 2.2 ms a step, D4 W256 bf16; nerdf.bench.step_timing).
        """
        raw = comp.decode_at(coeffs[:, 0], s, self.config.n_fourier)           # [R, M]
        return comp.density_activation(raw, self.config.density_activation)

    def parameter_groups(self) -> list[dict]:
        """Optimiser parameter groups; each may carry ``lr_scale``, a factor on the schedule's rate.

        The feature planes get their own group at ``grid_lr_scale`` x the MLP's rate: each texel
        only sees the gradient of the few points that land near it, so at the MLP's rate the
        planes would barely move in a short budget (K-planes / instant-ngp use ~1e-2). A vm grid
        copied from the teacher is already trained: scale 0 (GRID_LR_SCALES) keeps it frozen.
        """
        if self.grid is None:
            return [{"params": list(self.parameters()), "lr_scale": 1.0}]
        grid_ids = {id(p) for p in self.grid.parameters()}
        rest = [p for p in self.parameters() if id(p) not in grid_ids]
        if self.config.grid_lr_scale == 0:   # frozen at construction
            return [{"params": rest, "lr_scale": 1.0}]
        return [{"params": rest, "lr_scale": 1.0},
                {"params": list(self.grid.parameters()), "lr_scale": float(self.config.grid_lr_scale)}]

    def flops_per_ray(self) -> int:
        """2 x multiply-adds of the MLP (the dominant cost), the grid lookups and the Fourier
        decode."""
        c = self.config
        macs = self.in_dim() * c.width + (c.depth - 1) * c.width * c.width + c.width * c.n_outputs
        if self.grid is not None:
            macs += c.n_points * self.grid.macs_per_point()
        if c.head == "fourier":
            macs += 4 * 2 * c.n_fourier * c.n_samples
        return 2 * macs

    def flops_per_pixel(self) -> float:
        """Per frame pixel: one evaluation per upsample^2 pixels plus the upsampler's share."""
        if self.upsampler is None:
            return float(self.flops_per_ray())
        f2 = self.config.upsample ** 2
        return (self.flops_per_ray() + 2 * self.upsampler.macs_per_lowres_pixel()) / f2

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
