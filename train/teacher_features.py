"""The teacher's own factorised field as the student's path-point features (``--grid vm``).

A planes student (train/feature_grid.py) starts from random texels and must re-learn, at a third
of the resolution and through a sum of planes, what the grid teacher (train/grid_teacher.py)
already holds as products of planes and lines. This grid is a copy of the teacher's: the same VM
factorisation, resolution and components, with its density and appearance tables and its
appearance basis loaded from the teacher checkpoint (``init_from_teacher``), used as they are by
default (frozen; ``--grid-lr-scale`` > 0 fine-tunes them with the student). For each path point p(s_n) (model space, the box of the teacher) it gives

    f_0(p) = log(1 + sigma_T(p))          the teacher's density, compressed (sigma_T >= 0)
    f_1..A(p) = B a(p)                     the teacher's appearance features (A = app_dim)

so the student's MLP only has to learn how features along a ray integrate into colour, depth and
the Fourier series, not where the texture is. It stays one MLP evaluation per ray; the lookups
are 4 (plane) + 2 (line) taps per component and point, exported as Gather and weighted sums (see
grid_teacher.VMGrid._forward_channels_first), and the tables travel in the graph as initializers.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from nerdf.train import compositing as comp
from nerdf.train.density_integral import DensityIntegral
from nerdf.train.encoding import positional_encoding
from nerdf.train.grid_teacher import VMGrid, linear_corners, weighted_rows

# What a vm grid's config holds (a plain dict in the student's config and checkpoint); an
# optional "features" key says what the MLP sees (VM_FEATURES, default "points").
VM_KEYS = ("res", "n_density", "n_app", "app_dim", "box", "density_shift", "density_scale")
# An optional "density_volume" key ([X, Y, Z] or absent) bakes the density into a DensityVolume.
VM_FEATURES = ("points", "composited", "surface")
# Measured on horns at equal time (BENCHMARKS.md issue 21): surface with 64 points started at
# 21.0 dB untrained and reached 23.7 dB in 6 minutes; points reached 20.8 dB in 15.
DEFAULT_VM_FEATURES = "surface"
# surface: the path points coloured a ray (largest weights first). Measured on horns, untrained,
# 128 points: 1 -> 24.4, 2 -> 25.4, 4 -> 25.9 dB, 8 -> 26.1 (the teacher 26.1; BENCHMARKS.md).
DEFAULT_SURFACE_POINTS = 4
# The density along a ray: point samples at this many path points (the default away from NDC;
# untrained on horns, the teacher's colour at 4 points: 22.6 dB with 32 points, 25.1 with 64,
# 25.9 with 128, the teacher 26.1) ...
DEFAULT_VM_POINT_SAMPLES = 128
# ... or, on forward-facing (NDC) captures, integrated over this many slabs of depth
# (DensityIntegral): on horns, trained at equal time, 0.08 dB under the 128 point samples at
# 2.0x their frame rate and 0.55x the graph's bytes (BENCHMARKS.md issue 24).
DEFAULT_INTEGRAL_SEGMENTS = 48


def resolved_scale(teacher_config: dict[str, Any], scene_kind: str, width: int,
                   height: int) -> float:
    """The largest fraction (<= 1) of the teacher's grid resolution that the capture's images
    can resolve: about one texel per pixel across the box. NDC maps the image to [-1, 1], so a
    box of half extent b spans b * W texels' worth of pixels in x (b * H in y); a bounded scene's
    box [-1, 1] spans about the larger image side. The same fraction applies to every axis."""
    res, box = teacher_config["res"], teacher_config["box"]
    if scene_kind == "ndc":
        need = (box[0] * width, box[1] * height)
    else:
        need = (max(width, height), max(width, height))
    return float(min(1.0, need[0] / res[0], need[1] / res[1]))


def vm_config_from_teacher(teacher: Any, res_scale: float = 1.0,
                           features: str = DEFAULT_VM_FEATURES,
                           surface_points: int = DEFAULT_SURFACE_POINTS,
                           density_volume: float | None = None,
                           density_integral: int | None = None,
                           slab_colour_view: list[float] | None = None) -> dict[str, Any]:
    """The vm grid config that copies ``teacher`` (a GridTeacher) at res_scale x its resolution
    (``resolved_scale`` gives the fraction a capture's images need). ``slab_colour_view``
    ([W / 2f, H / 2f] of the NDC camera, ``reference_view``) bakes the slabs' colours into the
    density integral (DensityIntegral.bake_colour) in place of the appearance reads.

    Raises ValueError when the teacher is not a factorised grid (an analytic field or a NeRF MLP
    has no tables to copy).
    """
    cfg = getattr(teacher, "config", None)
    if not isinstance(cfg, dict) or cfg.get("type") != "grid":
        raise ValueError("--grid vm copies the teacher's factorised grid: it needs a grid teacher "
                         "checkpoint (nerdf-train teacher --model grid)")
    if not 0.0 < res_scale <= 1.0:
        raise ValueError(f"--vm-scale must be in (0, 1], got {res_scale}")
    if features not in VM_FEATURES:
        raise ValueError(f"--vm-features must be one of {', '.join(VM_FEATURES)}, got "
                         f"{features!r}")
    if density_volume is not None and not 0.0 < float(density_volume) <= 1.0:
        raise ValueError(f"--vm-density-volume must be in (0, 1] or off, got {density_volume}")
    if int(surface_points) < 1:
        raise ValueError(f"--vm-surface-points must be >= 1, got {surface_points}")
    if density_integral is not None:
        if features != "surface" or density_volume is not None:
            raise ValueError("--vm-density integral reads segments of the density integrated "
                             "along z: it needs --vm-features surface and no "
                             "--vm-density-volume")
        if isinstance(density_integral, bool) or int(density_integral) < 1:
            raise ValueError(f"--vm-density integral needs >= 1 segments (--points), got "
                             f"{density_integral!r}")
    if slab_colour_view is not None and density_integral is None:
        raise ValueError("--vm-colour slabs colours the density integral's slabs: it needs "
                         "--vm-density integral")
    res = [max(2, int(round(r * res_scale))) for r in cfg["res"]]
    if features == "surface" and cfg.get("head") != "mlp":
        raise ValueError("--vm-features surface colours the surface with the teacher's colour "
                         f"head, which must be the MLP head (the teacher's is {cfg.get('head')!r})")
    head = {"mlp_width": int(cfg["mlp_width"]), "view_pe": int(cfg["view_pe"]),
            "feat_pe": int(cfg["feat_pe"])} if features == "surface" else None
    return {"res": res, "features": features, "colour_head": head,
            "surface_points": int(surface_points),
            "density_integral": None if density_integral is None else int(density_integral),
            "slab_colour_view": None if slab_colour_view is None else
            [float(v) for v in slab_colour_view],
            "density_volume": None if density_volume is None else
            [max(2, int(round(r * float(density_volume)))) for r in cfg["res"]],
            "n_density": [int(c) for c in cfg["n_density"]],
            "n_app": [int(c) for c in cfg["n_app"]], "app_dim": int(cfg["app_dim"]),
            "box": [float(b) for b in cfg["box"]], "density_shift": float(cfg["density_shift"]),
            "density_scale": float(cfg["density_scale"])}


def vm_config_for_capture(teacher: Any, scene_kind: str, width: int, height: int,
                          res_scale: float | str = "auto",
                          features: str = DEFAULT_VM_FEATURES,
                          surface_points: int = DEFAULT_SURFACE_POINTS,
                          density_volume: float | None = None,
                          density_integral: int | None = None,
                          slab_colour_view: list[float] | None = None) -> dict[str, Any]:
    """``vm_config_from_teacher`` at ``res_scale``, or for "auto" at the fraction of the
    teacher's resolution that the capture's images (width x height) resolve. The integrated
    density (``density_integral``: its number of segments, the student's path points) needs a
    forward-facing capture (NDC: every ray crosses the same slabs of z)."""
    if density_integral is not None and scene_kind != "ndc":
        raise ValueError("--vm-density integral integrates along z, the direction forward-facing "
                         f"(NDC) rays run; this capture's scene is {scene_kind!r}")
    if res_scale == "auto":
        vm_config_from_teacher(teacher)   # a clear error first for a teacher without tables
        res_scale = resolved_scale(teacher.config, scene_kind, width, height)
    return vm_config_from_teacher(teacher, float(res_scale), features, surface_points,
                                  density_volume, density_integral, slab_colour_view)


def reference_view(ndc: dict[str, Any]) -> list[float]:
    """[W / 2f, H / 2f] of an NDC scene's camera (SceneInfo.ndc): the reference view's ray at
    model-space (x, y) has the world direction (x W / 2f, y H / 2f, -1)."""
    return [float(ndc["width"]) / (2.0 * float(ndc["focal"])),
            float(ndc["height"]) / (2.0 * float(ndc["focal"]))]


def integral_applies(scene_kind: str, features: str = DEFAULT_VM_FEATURES,
                     density_volume: float | None = None) -> bool:
    """Whether the density integrated over slabs of depth can serve a vm student: forward-facing
    (NDC) rays, which all cross the same slabs, with surface features and no baked volume."""
    return scene_kind == "ndc" and features == "surface" and density_volume is None


def default_vm_student(teacher: Any, scene_kind: str, width: int, height: int,
                       slab_colour_view: list[float] | None = None
                       ) -> tuple[dict[str, Any], int]:
    """(vm config, path points) of the vm student a capture gets by default: the teacher's
    tables at the resolution its images resolve, with the density integrated over
    DEFAULT_INTEGRAL_SEGMENTS slabs where ``integral_applies``, else sampled at
    DEFAULT_VM_POINT_SAMPLES points. Every command that builds a vm student without being told
    otherwise (nerdf-train, nerdf-pipeline, nerdf-bench) takes it from here.

    ``slab_colour_view`` (``reference_view`` of the scene) bakes each slab's colour as that view
    sees it beside the integral (``--vm-colour slabs``); it needs the integral."""
    if integral_applies(scene_kind):
        segments = DEFAULT_INTEGRAL_SEGMENTS
        return vm_config_for_capture(teacher, scene_kind, width, height,
                                     density_integral=segments,
                                     slab_colour_view=slab_colour_view), segments
    if slab_colour_view is not None:
        raise ValueError("--vm-colour slabs colours the density integral's slabs: it needs a "
                         f"forward-facing (NDC) capture; this capture's scene is {scene_kind!r}")
    return vm_config_for_capture(teacher, scene_kind, width, height), DEFAULT_VM_POINT_SAMPLES


def check_vm_config(vm: Any) -> None:
    """ValueError naming the field when ``vm`` is not a complete vm grid config."""
    if not isinstance(vm, dict):
        raise ValueError("student grid 'vm' needs its vm config (a dict), got "
                         f"{type(vm).__name__}")
    missing = [k for k in VM_KEYS if k not in vm]
    if missing:
        raise ValueError(f"student vm config is missing {missing}")
    for key in ("res", "n_density", "n_app", "box"):
        value = vm[key]
        if not isinstance(value, (list, tuple)) or len(value) != 3 or min(value) <= 0:
            raise ValueError(f"student vm {key} must be 3 positive numbers, got {value!r}")
    if min(vm["res"]) < 2 or int(vm["app_dim"]) < 1:
        raise ValueError("student vm res must be >= 2 and app_dim >= 1")
    volume = vm.get("density_volume")
    if volume is not None and (not isinstance(volume, (list, tuple)) or len(volume) != 3
                               or any(isinstance(v, bool) or not isinstance(v, int) or v < 2
                                      for v in volume)):
        raise ValueError(f"student vm density_volume must be 3 integers >= 2 (nodes per axis) "
                         f"or absent, got {volume!r}")
    points = vm.get("surface_points", 1)
    if isinstance(points, bool) or not isinstance(points, int) or points < 1:
        raise ValueError(f"student vm surface_points must be an integer >= 1, got {points!r}")
    integral = vm.get("density_integral")
    if integral is not None and (isinstance(integral, bool) or not isinstance(integral, int)
                                 or integral < 1):
        raise ValueError(f"student vm density_integral must be a number of segments >= 1 or "
                         f"absent, got {integral!r}")
    if integral is not None and (vm.get("features") != "surface" or volume is not None):
        raise ValueError("student vm density_integral needs features 'surface' and no "
                         "density_volume")
    view = vm.get("slab_colour_view")
    if view is not None and (not isinstance(view, (list, tuple)) or len(view) != 2
                             or not all(isinstance(v, (int, float)) and v > 0 for v in view)):
        raise ValueError(f"student vm slab_colour_view must be 2 positive numbers (W / 2f, "
                         f"H / 2f) or absent, got {view!r}")
    if view is not None and integral is None:
        raise ValueError("student vm slab_colour_view colours the density integral's slabs: it "
                         "needs density_integral")
    if vm.get("features", "points") not in VM_FEATURES:
        raise ValueError(f"student vm features must be one of {VM_FEATURES}, got "
                         f"{vm.get('features')!r}")


class DensityVolume(nn.Module):
    """The teacher's raw density (before its shift and softplus) on a dense lattice of nodes,
    corners aligned; forward(u [P, 3] in [-1, 1]) -> [P] by trilinear interpolation.

    Why: a VM lookup reads 4 + 2 taps of every one of the 24 density components; the lattice
    reads 8 single values. The trilinear interpolant of a plane x line product at the VM's own
    nodes is exactly the VM's bilinear x linear one, so a lattice at the teacher's resolution
    is the teacher's density to float rounding; a coarser one trades detail for bytes.

    Args:
        res: [X, Y, Z] nodes per axis (>= 2 each). Values start at zero; ``bake`` fills them.
    """

    def __init__(self, res: list[int]) -> None:
        super().__init__()
        self.res = [int(r) for r in res]
        x, y, z = self.res
        self.values = nn.Parameter(torch.zeros(z * y * x, 1))   # rows: (k * Y + j) * X + i

    def forward(self, u: Tensor) -> Tensor:
        x, y, _ = self.res
        (i0, i1, fx), (j0, j1, fy), (k0, k1, fz) = (linear_corners(u[:, a], n)
                                                      for a, n in enumerate(self.res))
        rows, weights = [], []
        for k, wz in ((k0, 1 - fz), (k1, fz)):
            for j, wy in ((j0, 1 - fy), (j1, fy)):
                for i, wx in ((i0, 1 - fx), (i1, fx)):
                    rows.append((k * y + j) * x + i)
                    weights.append(wz * wy * wx)
        if torch.onnx.is_in_onnx_export():
            # Eight 1-D Gathers and a running sum: stacking the corners into [P, 8] and slicing
            # them again cost onnxruntime more than the reads (Concat + Split, 40% of a frame).
            flat = self.values[:, 0]
            out = flat[rows[0]] * weights[0]
            for r, w in zip(rows[1:], weights[1:]):
                out = out + flat[r] * w
            return out
        return weighted_rows(self.values, torch.stack(rows, 1), torch.stack(weights, 1))[:, 0]

    @torch.no_grad()
    def bake(self, density: VMGrid, chunk: int = 1 << 18) -> None:
        """values[node] = the VM density's raw sum at the node's coordinates in [-1, 1]^3."""
        x, y, z = self.res
        axes = [torch.linspace(-1.0, 1.0, n) for n in (z, y, x)]
        zz, yy, xx = torch.meshgrid(*axes, indexing="ij")
        nodes = torch.stack([xx.reshape(-1), yy.reshape(-1), zz.reshape(-1)], dim=-1)
        for start in range(0, nodes.shape[0], chunk):
            part = nodes[start:start + chunk]
            self.values[start:start + part.shape[0], 0] = density(part, sum_all=True)


class TeacherFieldGrid(nn.Module):
    """The teacher's VM density and appearance grids; forward(points [P, 3]) -> [1 + A, P].

    Args:
        vm: plain dict with VM_KEYS (``vm_config_from_teacher``). Tables start random here;
            ``init_from_teacher`` loads the teacher's.
    """

    def __init__(self, vm: dict[str, Any]) -> None:
        super().__init__()
        check_vm_config(vm)
        res = [int(r) for r in vm["res"]]
        # The density as the teacher's VM tables, or baked on a dense lattice (DensityVolume:
        # 8 reads a point instead of 6 a component, the frame rate of a vm graph).
        volume = vm.get("density_volume")
        self.density = DensityVolume(volume) if volume else VMGrid(res, vm["n_density"], 0.1)
        # surface features with the density integrated along z (DensityIntegral): baked from
        # the density tables whenever they change (loaded from a checkpoint or a teacher).
        # slab colours (vm["slab_colour_view"]): the integral also holds each slab's colour as
        # the reference view sees it, so no appearance is read along a ray (an MPI, baked).
        self.slab_colour_view = vm.get("slab_colour_view")
        self.integral = DensityIntegral(res[:2], int(vm["density_integral"]),
                                        colour=self.slab_colour_view is not None) \
            if vm.get("density_integral") else None
        self._integral_baked = False
        if self.integral is not None:
            self.register_load_state_dict_post_hook(lambda module, _keys: module.bake_integral())
        self.app = VMGrid(res, vm["n_app"], 0.1)
        self.basis = nn.Linear(sum(int(c) for c in vm["n_app"]), int(vm["app_dim"]), bias=False)
        self.inv_box = tuple(1.0 / float(b) for b in vm["box"])   # Python floats: graph constants
        self.shift = float(vm["density_shift"])
        self.scale = float(vm["density_scale"])
        self.app_dim = int(vm["app_dim"])
        self._density_components = sum(int(c) for c in vm["n_density"])
        self._app_components = sum(int(c) for c in vm["n_app"])
        self.features = vm.get("features", "points")
        self.composite = self.features in ("composited", "surface")   # one feature row a ray
        # surface: the teacher's colour head (a copy, fine-tuned) colours the expected surface;
        # its logits are the prior the student's colour starts from (Student.forward).
        self.head = None
        # surface: how many path points (largest weights first) are coloured a ray; 1, the
        # first version's single lookup at the expected surface, for checkpoints without it.
        self.surface_points = int(vm.get("surface_points", 1))
        head = vm.get("colour_head")
        if self.features == "surface" and head:
            self.view_pe, self.feat_pe = int(head["view_pe"]), int(head["feat_pe"])
            in_dim = self.app_dim * (1 + 2 * self.feat_pe) + 3 * (1 + 2 * self.view_pe)
            w = int(head["mlp_width"])
            self.head = nn.Sequential(nn.Linear(in_dim, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(),
                                      nn.Linear(w, 3))

    @torch.no_grad()
    def bake_integral(self) -> None:
        """(Re)fill the density integral from the current density tables (no-op without one)."""
        if self.integral is None:
            return
        # check_vm_config keeps a density lattice and an integral apart: the tables are VM's.
        self.integral.bake(self._sigma_in_box, self.inv_box[2], vm_nodes(self.density)[2],
                           self._sigma_on_nodes)
        if self.slab_colour_view is not None:
            self.integral.bake_colour(self._reference_colour, self.inv_box[2])
        self._integral_baked = True

    def _reference_colour(self, u: Tensor) -> Tensor:
        """The teacher's colour [P, 3] at box coordinates u [P, 3], seen along the reference
        view's ray through it: in NDC that ray runs along z, with the world direction
        (x W / 2f, y H / 2f, -1) at model-space (x, y) (``slab_colour_view`` holds W / 2f and
        H / 2f)."""
        sx, sy = self.slab_colour_view
        dirs = torch.stack([u[:, 0] * (sx / self.inv_box[0]), u[:, 1] * (sy / self.inv_box[1]),
                            -torch.ones_like(u[:, 0])], dim=-1)
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
        app = self.basis(self.app(u))
        return torch.sigmoid(self.colour_logits(app, dirs))

    @property
    def n_components(self) -> int:
        """VM components read a point: the appearance's, and the density's unless a lattice
        holds the density."""
        point_density = isinstance(self.density, VMGrid) and self.integral is None
        app = 0 if self.slab_colour_view is not None else self._app_components
        return (self._density_components if point_density else 0) + app

    @property
    def out_channels(self) -> int:
        """Features per point: log(1 + sigma) and the A appearance features."""
        return 1 + self.app_dim

    def ray_channels(self, n_points: int) -> int:
        """Features per ray: N points x (1 + A), or composited A + 2 + N (see ray_features); with
        slab colours 3 + 2 + N (the composited colour in place of the appearance)."""
        if self.slab_colour_view is not None:
            return 3 + 2 + n_points
        if self.composite:
            return self.app_dim + 2 + n_points
        return n_points * self.out_channels

    def _grid_coords(self, points: Tensor) -> Tensor:
        u = torch.stack([points[:, i] * self.inv_box[i] for i in range(3)], dim=-1)
        return torch.clamp(u, -1.0, 1.0)

    def sigma_at(self, points: Tensor) -> Tensor:
        """The teacher's density [P] (per model-space unit length) at model-space points [P, 3]
        (outside the box: the border's)."""
        return self._sigma_in_box(self._grid_coords(points))

    def _sigma_in_box(self, u: Tensor) -> Tensor:
        """The teacher's density [P] at box coordinates u [P, 3] in [-1, 1]."""
        raw = self.density(u) if isinstance(self.density, DensityVolume) else \
            self.density(u, sum_all=True)
        return F.softplus(raw + self.shift) * self.scale

    def _sigma_on_nodes(self, u_z: float) -> Tensor:
        """``_sigma_in_box`` at every (x, y) node of the density tables at height u_z, [Y, X]
        (the integral's texels are those nodes)."""
        return F.softplus(self.density.sum_on_xy_nodes(u_z) + self.shift) * self.scale

    def app_at(self, points: Tensor) -> Tensor:
        """The teacher's appearance features [P, A] at model-space points [P, 3]."""
        return self.basis(self.app(self._grid_coords(points)))

    def fields(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """(sigma_at, app_at) of the same points."""
        return self.sigma_at(points), self.app_at(points)

    def forward(self, points: Tensor) -> Tensor:
        """Channel-major features of model-space points.

        Args:
            points: [P, 3] model-space points; outside the box they take the box's border value.
        Returns:
            [1 + A, P]: row 0 is log(1 + sigma_T), rows 1..A the appearance features.
        """
        sigma, app = self.fields(points)
        return torch.cat([torch.log1p(sigma)[:, None], app], dim=-1).t()

    def colour_logits(self, app: Tensor, dirs: Tensor) -> Tensor:
        """The teacher's colour head before its sigmoid: app [R, A], unit world directions
        [R, 3] -> [R, 3]."""
        parts = [positional_encoding(app, self.feat_pe) if self.feat_pe else app,
                 positional_encoding(dirs, self.view_pe)]
        return self.head(torch.cat(parts, dim=-1))

    def ray_features(self, o_s: Tensor, d_s: Tensor, s_points: Tensor,
                     dirs: Tensor | None = None, background: Tensor | None = None
                     ) -> tuple[Tensor, Tensor | None]:
        """``features: composited``: the path points composited as the teacher renders, [R, F].

        With alpha_n = 1 - exp(-sigma_n |d_s| / N) at the N path points (bins of width 1/N in s)
        and w_n = T_n alpha_n,

            F = [sum_n w_n a_n (A), sum_n w_n (opacity), sum_n w_n s_n (depth in s),
                 log(1 + sigma_n) for each n (N)],

        so the MLP starts from the teacher's own colour feature of the ray and its geometry, and
        learns what N coarse samples miss (thin surfaces between them, view effects).

        Args:
            o_s, d_s: [R, 3] model-space rays; s_points: [R, N] the path points' s.
            dirs: [R, 3] unit world directions (the colour head's view input; surface only).
            background: [3] the scene's background colour (surface with k > 1; default black).
        Returns:
            (features [R, F], colour prior logits [R, 3] or None).
        """
        d_norm = torch.sqrt((d_s * d_s).sum(-1, keepdim=True))                 # |d_s| [R, 1]
        if self.features == "surface":
            return self._surface_features(o_s, d_s, s_points, d_norm, dirs, background)
        points = o_s[None] + s_points.t()[:, :, None] * d_s[None]              # [N, R, 3]
        n, r = points.shape[0], points.shape[1]
        sigma, app = self.fields(points.reshape(-1, 3))
        sigma = sigma.reshape(n, r).t()                                       # [R, N]
        weights = comp.compositing_weights(sigma, d_norm / n)                 # [R, N]
        app = app.reshape(n, r, self.app_dim).transpose(0, 1)                 # [R, N, A]
        colour = (weights[..., None] * app).sum(1)                            # [R, A]
        opacity = weights.sum(-1, keepdim=True)
        depth = (weights * s_points).sum(-1, keepdim=True)
        return torch.cat([colour, opacity, depth, torch.log1p(sigma)], dim=-1), None

    def _surface_features(self, o_s: Tensor, d_s: Tensor, s_points: Tensor,
                          d_norm: Tensor, dirs: Tensor | None, background: Tensor | None
                          ) -> tuple[Tensor, Tensor | None]:
        """``features: surface``: density at the N path points, appearance read only where the
        ray's light comes from. With k = ``surface_points``:

            k = 1: a single lookup at the expected surface s* = sum_n w_n s_n / sum_n w_n;
            k > 1: lookups at the k path points of largest weight w_n, coloured by the teacher's
                   head and composited with those weights (the teacher's render with the ray's
                   other N - k points left out; see _top_k_colour);
            F = [a (A, weight-averaged over the k points), sum_n w_n (opacity), s*,
                 log(1 + sigma_n) for each n (N)].

        The density tables are cheap (24 components), so N can be large (fine surfaces are not
        missed between points) while the 72-component appearance is looked up k times a ray.
        Measured on horns (two held-out views, untrained): k = 1 at N = 64 is 23.7 dB against
        the photographs; k = 4 at N = 128 25.9 dB, the teacher 26.1 (BENCHMARKS.md issue 21).
        """
        n, r = s_points.shape[1], o_s.shape[0]
        if self.integral is not None:
            # N segments of the integrated density instead of N point samples (DensityIntegral):
            # the bins themselves, so a training jitter of s_points does not change them.
            if not self._integral_baked:
                if torch.onnx.is_in_onnx_export():
                    raise RuntimeError("the density integral must be baked before export")
                self.bake_integral()
            if n != self.integral.n_segments:
                raise ValueError(f"the density integral has {self.integral.n_segments} "
                                 f"segments, the student reads {n} path points")
            if self.slab_colour_view is not None:    # the slabs' own colours, one read
                features, prior, _ = self.slab_ray_features(o_s, d_s, background)
                return features, prior
            tau, s_points, _ = self.integral.read(o_s, d_s, self.inv_box)
            sigma = tau * (n / d_norm)                       # the segment's mean density
            weights = comp.compositing_weights(tau, torch.ones_like(tau[:, :1]))
        else:
            points = o_s[None] + s_points.t()[:, :, None] * d_s[None]          # [N, R, 3]
            sigma = self.sigma_at(points.reshape(-1, 3)).reshape(n, r).t()    # [R, N]
            weights = comp.compositing_weights(sigma, d_norm / n)
        opacity = weights.sum(-1, keepdim=True)
        s_star = (weights * s_points).sum(-1, keepdim=True) / (opacity + 1e-6)
        geometry = [opacity, s_star, torch.log1p(sigma)]
        if self.surface_points > 1:
            app, prior = self._top_k_colour(o_s, d_s, s_points, weights, opacity, dirs,
                                            background)
            return torch.cat([app] + geometry, dim=-1), prior
        surface = o_s + torch.clamp(s_star, 0.0, 1.0) * d_s                    # [R, 3]
        app = self.app_at(surface)
        prior = self.colour_logits(app, dirs) if self.head is not None and dirs is not None \
            else None
        return torch.cat([app] + geometry, dim=-1), prior

    def slab_ray_features(self, o_s: Tensor, d_s: Tensor, background: Tensor | None = None
                          ) -> tuple[Tensor, Tensor, Tensor]:
        """Slab colours (``slab_colour_view``): all S segments of NDC rays [R, 3] read, and

            c = sum_n w_n C_n + (1 - opacity) background,
            F = [c (3), opacity, s*, log(1 + sigma_n) (N)],  prior = logit(c)

        (c clamped to [1e-4, 1 - 1e-4]). Returns (F [R, 5 + S], prior [R, 3], the segments'
        weights w [R, S]: where the frame's pixels look for their slabs, ``shade_slabs``)."""
        n = self.integral.n_segments
        tau, s_points, colours = self.integral.read(o_s, d_s, self.inv_box)
        d_norm = torch.sqrt((d_s * d_s).sum(-1, keepdim=True))
        sigma = tau * (n / d_norm)                           # the segment's mean density
        weights = comp.compositing_weights(tau, torch.ones_like(tau[:, :1]))
        opacity = weights.sum(-1, keepdim=True)
        s_star = (weights * s_points).sum(-1, keepdim=True) / (opacity + 1e-6)
        colour = self._composite_slabs(weights, colours, opacity, background)
        prior = torch.log(colour) - torch.log1p(-colour)
        return torch.cat([colour, opacity, s_star, torch.log1p(sigma)], dim=-1), prior, weights

    def shade_slabs(self, o_s: Tensor, d_s: Tensor, slabs: Tensor,
                    background: Tensor | None = None, gain: Tensor | None = None) -> Tensor:
        """The slab colours of NDC rays [P, 3] composited over only the slabs [P, k] (long,
        ascending: front to back) each ray is told to look at, [P, 3]: what a frame pixel
        costs when its block's ray has found where the light comes from (train/upsampler.py).

        ``gain`` [P, 1] >= 1 scales the k slabs' light (up to an opacity of 1): the share of
        the light the other slabs hold, taken to have the colour of the k slabs'."""
        tau, _, colours = self.integral.read(o_s, d_s, self.inv_box, slabs)
        weights = comp.compositing_weights(tau, torch.ones_like(tau[:, :1]))
        if gain is not None:
            opacity = weights.sum(-1, keepdim=True)
            weights = weights * torch.minimum(gain, 1.0 / torch.clamp(opacity, min=1e-6))
        return self._composite_slabs(weights, colours, weights.sum(-1, keepdim=True), background)

    def _composite_slabs(self, weights: Tensor, colours: Tensor, opacity: Tensor,
                         background: Tensor | None) -> Tensor:
        colour = self.integral.slab_colour(weights, colours)
        if background is not None:
            colour = colour + (1.0 - opacity) * background
        return torch.clamp(colour, 1e-4, 1.0 - 1e-4)

    def _top_k_colour(self, o_s: Tensor, d_s: Tensor, s_points: Tensor, weights: Tensor,
                      opacity: Tensor, dirs: Tensor | None, background: Tensor | None
                      ) -> tuple[Tensor, Tensor | None]:
        """Appearance and colour at the k path points of largest weight.

            c = opacity * sum_k w_k c_k / sum_k w_k + (1 - opacity) * background
                (c = sum_k w_k c_k / sum_k w_k without a background),
            prior = logit(c) (clamped to [1e-4, 1 - 1e-4]),
        with c_k = sigmoid(head(a(p(s_k)), view)); the features' appearance is
        sum_k w_k a_k / sum_k w_k. Returns (appearance [R, A], prior [R, 3] or None).
        """
        k = min(self.surface_points, s_points.shape[1])
        top_w, top_i = torch.topk(weights, k, dim=-1)                          # [R, k]
        top_s = torch.gather(s_points.expand(weights.shape[0], -1), 1, top_i)
        share = top_w / (top_w.sum(-1, keepdim=True) + 1e-6)                   # [R, k]
        points = o_s[:, None] + top_s[..., None] * d_s[:, None]               # [R, k, 3]
        app = self.app_at(points.reshape(-1, 3)).reshape(-1, k, self.app_dim)  # [R, k, A]
        mean_app = (share[..., None] * app).sum(1)
        if self.head is None or dirs is None:
            return mean_app, None
        view = dirs[:, None].expand(-1, k, -1).reshape(-1, 3)
        colour = torch.sigmoid(self.colour_logits(app.reshape(-1, self.app_dim), view))
        colour = (share[..., None] * colour.reshape(-1, k, 3)).sum(1)          # [R, 3]
        if background is not None:
            colour = colour * opacity + (1.0 - opacity) * background
        colour = torch.clamp(colour, 1e-4, 1.0 - 1e-4)
        return mean_app, torch.log(colour) - torch.log1p(-colour)

    def macs_per_point(self) -> int:
        """Per point and component: 4 plane taps, 2 line taps and the plane-line product; the
        appearance basis (sum n_app x A); a density volume's 8 taps; the density sum and
        activation are ignored."""
        n_app = sum(p.shape[-1] for p in self.app.planes)
        volume = 8 if isinstance(self.density, DensityVolume) else 0
        integral = 5 if self.integral is not None else 0    # 1 tap of Z, 4 of log D a segment
        if self.slab_colour_view is not None:              # 4 taps of rgb, no appearance read
            return integral + 12
        return 7 * self.n_components + n_app * self.app_dim + volume + integral

    def table_bytes(self, bytes_per_value: int = 4) -> int:
        """Bytes of the density and appearance tables (what the graph carries: the density
        integral in place of the density tables where there is one)."""
        density = [self.integral.log_d_table, self.integral.z_table] \
            if self.integral is not None \
            else \
            list(self.density.parameters())
        if self.slab_colour_view is not None:     # the slab colours replace the appearance
            return bytes_per_value * sum(p.numel() for p in [self.integral.z_table,
                                                             self.integral.shade_table])
        return bytes_per_value * sum(p.numel() for p in density + list(self.app.parameters()))


def has_vm_density(student: nn.Module) -> bool:
    """Whether ``student`` reads the teacher's density through VM tables (a lattice can be baked)."""
    grid = getattr(student, "grid", None)
    return (isinstance(grid, TeacherFieldGrid) and isinstance(grid.density, VMGrid)
            and grid.integral is None)   # an integral student's graph reads no point density


def vm_nodes(grid: VMGrid) -> list[int]:
    """A VM grid's resolution [X, Y, Z], read from its lines (pair k's runs along axis 2 - k)."""
    return [int(grid.lines[2].shape[0]), int(grid.lines[1].shape[0]),
            int(grid.lines[0].shape[0])]


@torch.no_grad()
def bake_density_lattice(student: nn.Module) -> bool:
    """Replace a vm student's density tables by a DensityVolume at their own resolution, baked
    from them, and record it in the student's config (``vm["density_volume"]``); the student's
    answers stay the same to float rounding (the lattice is exact at the tables' nodes).

    What ``nerdf-export --density-lattice`` does before tracing: the graph then reads 8 values a
    path point instead of 6 taps of each of the 24 density components (horns at 504x378, 2
    threads: 3.1x the frame rate at the same PSNR, BENCHMARKS.md), for 3.5x the table bytes.
    Returns False (and changes nothing) when the student has no VM density tables: a planes
    student, or a lattice already.
    """
    if not has_vm_density(student):
        return False
    grid = student.grid
    res = vm_nodes(grid.density)
    volume = DensityVolume(res)
    volume.bake(grid.density)
    volume.values.requires_grad_(False)
    grid.density = volume
    student.config.vm = {**student.config.vm, "density_volume": res}
    return True


@torch.no_grad()
def init_from_teacher(grid: TeacherFieldGrid, teacher: Any) -> None:
    """Load a GridTeacher's density and appearance tables (resampled to the grid's resolution,
    corners aligned, as the teacher's own upsampling does) and its appearance basis; a density
    volume is baked from the teacher's density tables at their own resolution."""
    vm_config_from_teacher(teacher)   # a clear error for a teacher without tables
    target = vm_nodes(grid.app)
    names = ("density", "app")
    if isinstance(grid.density, DensityVolume):   # the teacher's own tables at its nodes
        grid.density.bake(copy.deepcopy(teacher.density).cpu())
        names = ("app",)
    for name in names:
        source = copy.deepcopy(getattr(teacher, name)).cpu()
        if [int(r) for r in teacher.config["res"]] != target:
            source.resized(target)
        mine = getattr(grid, name)
        for mine_p, theirs in zip(list(mine.parameters()), list(source.parameters())):
            if mine_p.shape != theirs.shape:
                raise ValueError(f"vm grid {name}: teacher table {tuple(theirs.shape)} does not "
                                 f"fit the student's {tuple(mine_p.shape)}")
            mine_p.copy_(theirs)
    grid.basis.weight.copy_(teacher.basis.weight)
    if grid.head is not None:
        grid.head.load_state_dict(teacher.head.state_dict())
    grid.bake_integral()
