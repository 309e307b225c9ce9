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
import math
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from nerdf.train import compositing as comp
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


def default_vm_student(teacher: Any, scene_kind: str, width: int,
                       height: int) -> tuple[dict[str, Any], int]:
    """(vm config, path points) of the vm student a capture gets by default: the teacher's
    tables at the resolution its images resolve, with the density integrated over
    DEFAULT_INTEGRAL_SEGMENTS slabs where ``integral_applies``, else sampled at
    DEFAULT_VM_POINT_SAMPLES points. Every command that builds a vm student without being told
    otherwise (nerdf-train, nerdf-pipeline, nerdf-bench) takes it from here."""
    if integral_applies(scene_kind):
        segments = DEFAULT_INTEGRAL_SEGMENTS
        return vm_config_for_capture(teacher, scene_kind, width, height,
                                     density_integral=segments), segments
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


# A slab's optical depth is held at this: light past it is below exp(-30) of what entered (the
# ray is opaque there either way), and bounded values stay exact enough in fp16 tables.
MAX_SLAB_DEPTH = 30.0
# log(D + floor) is what the slab table holds, and what is interpolated between texels.
LOG_DEPTH_FLOOR = 1e-4
# How a ray's segments are read (DensityIntegral.segments): the depth the slab's light comes
# from is Z_n at the texel nearest the ray's (x, y) at the segment's middle (one tap), then log
# D_n is interpolated at the ray's (x, y) at that depth (four taps): 5 gathers a segment. The
# first version read both tables bilinearly at the middle and again at the depth found (16
# gathers). Horns views 0 and 4, a trained 48-segment student: 26.10 dB that way, 26.04 this
# way, at 1.53x the frame rate (0.403 -> 0.617 FPS, 504x378, 2 threads); BENCHMARKS.md issue
# 24. Without the second read (D at the middle): -0.5 dB (S = 32, untrained; far views drift 5
# texels a slab).


def _ray_xy(o_s: Tensor, d_s: Tensor, s_at: Tensor, inv_box: tuple[float, ...]
            ) -> tuple[Tensor, Tensor]:
    """A ray's (x, y) in box coordinates (clamped to [-1, 1]) at s_at [R or 1, S]: two [R, S]."""
    return tuple(torch.clamp((o_s[:, a:a + 1] + s_at * d_s[:, a:a + 1]) * inv_box[a], -1.0, 1.0)
                 for a in (0, 1))


class DensityIntegral(nn.Module):
    """The teacher's density integrated over S slabs of NDC depth, on the density tables' (x, y)
    nodes; ``segments`` reads a ray's S segments from it.

    In NDC every ray is o + s d with o_z = -1 and d_z = 2 (``runtime.cameras.ndc_rays``), so the
    ray's segment [n / S, (n + 1) / S] of s is the same slab z in [z_n, z_n+1] for every ray,
    z_n = -1 + 2 n / S (model space). Per slab and (x, y) node the tables hold

        D_n(x, y) = int_{z_n}^{z_n+1} sigma(x, y, z) dz                  the slab's optical depth
        Z_n(x, y) = int w z dz / int w dz,  w(z) = sigma(z) exp(-int_{z_n}^{z} sigma)
                                                  the depth the slab's light comes from

    (trapezoids at twice the density tables' z rate; D_n held at MAX_SLAB_DEPTH; Z_n the slab's
    middle where it is empty). A segment then carries the optical depth tau_n = D_n(x, y)
    |d| / |d_z|, read where the ray crosses the slab's light: Z_n is looked up at the texel
    nearest the ray at the segment's middle, and D_n at the ray's (x, y) at that depth. That is
    exact for a ray along z, and for a slanted one it finds where the ray meets a thin surface
    (far views of horns drift 5 texels a slab at S = 32). However thin a surface inside the
    slab, it is counted: S segments see what S point samples miss between them (horns needed
    128 samples). Z_n is where the appearance is read: the front of what the slab holds, as the
    light sees it, not the mean of everything in it. A segment is 5 taps of two 1-D tables,
    where a point sample is 8 taps of one for each of its density components.

    Args:
        res_xy: [X, Y] nodes (>= 2 each), the density tables' own; n_segments: S (>= 1).
            ``bake`` fills the tables, buffers kept out of checkpoints (rebuilt from the density
            tables, which are in them).
    """

    def __init__(self, res_xy: list[int], n_segments: int, colour: bool = False) -> None:
        super().__init__()
        self.res_xy = [int(r) for r in res_xy]
        self.n_segments = int(n_segments)
        x, y = self.res_xy
        # Slab colours (``bake_colour``): rows (log D_n, C_n rgb), so that one Gather index
        # fetches a tap's depth and colour together (onnxruntime's Gather costs about the same
        # per index for 1 or 4 values). None without: the appearance is then read at the
        # surface (TeacherFieldGrid).
        self.register_buffer("shade_table", torch.zeros(self.n_segments * y * x, 4)
                             if colour else None, persistent=False)
        # Rows (n * Y + j) * X + i: the rays of a frame read neighbouring rows of each slab.
        # Two 1-D tables rather than one [V, 2]: onnxruntime weights a [P] gather by a [P]
        # weight much faster than it broadcasts [P, 2] * [P, 1]. log(D + LOG_DEPTH_FLOOR) is
        # stored, so the graph takes no logarithm per tap.
        self.register_buffer("log_d_table", torch.full((self.n_segments * y * x,),
                                                       math.log(LOG_DEPTH_FLOOR)),
                             persistent=False)
        self.register_buffer("z_table", torch.zeros(self.n_segments * y * x), persistent=False)

    def slab_depths(self) -> Tensor:
        """D_n at every node, [S * Y * X] (rows as the tables)."""
        return torch.exp(self.log_d_table) - LOG_DEPTH_FLOOR

    def slab_edges(self) -> Tensor:
        """z_n, n = 0..S: the slabs' edges in model space (NDC z)."""
        return -1.0 + 2.0 * torch.arange(self.n_segments + 1, dtype=torch.float64) / \
            self.n_segments

    @torch.no_grad()
    def bake(self, sigma: Any, inv_box_z: float, z_nodes: int) -> None:
        """Fill the tables from ``sigma(u [P, 3] in [-1, 1]) -> [P]`` (density per model-space
        unit length; u = model * inv_box, clamped to the box as every lookup is), integrating
        each slab at twice the rate of ``z_nodes`` nodes over the box's z."""
        x, y = self.res_xy
        yy, xx = torch.meshgrid(torch.linspace(-1.0, 1.0, y), torch.linspace(-1.0, 1.0, x),
                                indexing="ij")
        plane = torch.stack([xx.reshape(-1), yy.reshape(-1)], dim=-1)
        edges = self.slab_edges()
        slab_nodes = (z_nodes - 1) * inv_box_z * float(edges[1] - edges[0]) / 2.0
        steps = max(2, 2 * math.ceil(slab_nodes))
        d_rows = self.log_d_table.view(self.n_segments, y * x)
        z_rows = self.z_table.view(self.n_segments, y * x)
        for n in range(self.n_segments):
            zs = torch.linspace(float(edges[n]), float(edges[n + 1]), steps + 1)
            h = float(zs[1] - zs[0])
            depth = torch.zeros(y * x)          # int sigma dz so far inside the slab
            light = torch.zeros(y * x)          # int w dz, w = sigma exp(-depth)
            light_z = torch.zeros(y * x)        # int w z dz
            previous = None
            for q, z in enumerate(zs.tolist()):
                u_z = min(1.0, max(-1.0, z * inv_box_z))
                here = sigma(torch.cat([plane, torch.full((y * x, 1), u_z)], dim=-1)).float()
                trapezoid = 0.5 * h if q in (0, steps) else h
                if previous is not None:
                    depth_at = depth + 0.5 * (previous + here) * h
                else:
                    depth_at = depth
                w = here * torch.exp(-depth_at)
                light += trapezoid * w
                light_z += trapezoid * w * z
                depth, previous = depth_at, here
            middle = 0.5 * float(edges[n] + edges[n + 1])
            z_rows[n] = torch.where(light > 1e-9, light_z / torch.clamp(light, min=1e-9),
                                    torch.full_like(light, middle))
            d_rows[n] = torch.log(torch.clamp(depth, max=MAX_SLAB_DEPTH) + LOG_DEPTH_FLOOR)

    def segments(self, o_s: Tensor, d_s: Tensor, inv_box: tuple[float, ...]
                 ) -> tuple[Tensor, Tensor]:
        """Optical depth and light depth of NDC rays' S segments.

        Args:
            o_s, d_s: [R, 3] model-space (NDC) rays, o_z = -1 and d_z = 2.
            inv_box: (1 / box_x, 1 / box_y, 1 / box_z), model space to [-1, 1].
        Returns:
            (tau [R, S] >= 0, s_c [R, S]: the s at which each segment's light comes from (Z_n
            on the ray), its middle where it holds no density).
        """
        tau, s_c, _ = self.read(o_s, d_s, inv_box)
        return tau, s_c

    def read(self, o_s: Tensor, d_s: Tensor, inv_box: tuple[float, ...],
             slabs: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
        """``segments`` and, with slab colours, each segment's colour read with its D, channels
        first: (tau, s_c, colours [3, R, S] or None). ``slabs`` [R, k] (long, ascending): read
        only those slabs of each ray (then S = k)."""
        steps = torch.arange(self.n_segments, device=o_s.device)[None] if slabs is None \
            else slabs                                                           # [1 | R, S]
        middle = (steps.to(o_s.dtype) + 0.5) / self.n_segments
        # Where the light comes from, first; then the optical depth where the ray crosses that
        # depth: a slanted ray meets a thin surface at that (x, y), not at the middle's.
        s_c = self._light_depth(o_s, d_s, steps, middle, inv_box)
        depth, colours = self._depth_at(o_s, d_s, steps, s_c, inv_box)
        d_norm = torch.sqrt((d_s * d_s).sum(-1, keepdim=True))
        tau = depth * (d_norm / torch.clamp(torch.abs(d_s[:, 2:3]), min=1e-6))
        return tau, s_c, colours

    @staticmethod
    def slab_colour(weights: Tensor, colours: Tensor) -> Tensor:
        """The slabs' colours composited along rays: sum_n w_n C_n(x_n, y_n), [R, 3].

        Args:
            weights: [R, S] compositing weights of the segments.
            colours: ``read``'s [3, R, S], channels first: the weights then broadcast along
                the leading axis, which onnxruntime does at the rate of a same-shape product
                (along the last one it was 16x slower, and a batched [1, S] x [S, 3] MatMul
                5x; measured, 1 thread).
        """
        return (colours * weights[None]).sum(-1).t()

    @torch.no_grad()
    def bake_colour(self, colour: Any, inv_box_z: float, min_depth: float = 1e-3,
                    chunk: int = 1 << 16) -> None:
        """Fill the slab colours from ``colour(u [P, 3] in [-1, 1]) -> [P, 3]`` read at each
        slab's light depth Z_n (after ``bake``): C_n(x, y) = colour(x, y, Z_n(x, y)).

        Only texels whose slab holds light (D_n > min_depth) are coloured; an empty texel takes
        the mean of its coloured neighbours, weighted by their opacity, so that the bilinear
        read at a surface's edge does not mix in a colour nobody sees (zero where none is).
        """
        x, y = self.res_xy
        yy, xx = torch.meshgrid(torch.linspace(-1.0, 1.0, y), torch.linspace(-1.0, 1.0, x),
                                indexing="ij")
        plane = torch.stack([xx.reshape(-1), yy.reshape(-1)], dim=-1)
        depths = self.slab_depths().view(self.n_segments, y * x)
        z_rows = self.z_table.view(self.n_segments, y * x)
        self.shade_table[:, 0] = self.log_d_table
        table = self.shade_table[:, 1:].view(self.n_segments, y * x, 3)
        for n in range(self.n_segments):
            lit = torch.nonzero(depths[n] > min_depth)[:, 0]
            rgb = torch.zeros(y * x, 3)
            for start in range(0, lit.numel(), chunk):
                idx = lit[start:start + chunk]
                u_z = torch.clamp(z_rows[n, idx] * inv_box_z, -1.0, 1.0)[:, None]
                rgb[idx] = colour(torch.cat([plane[idx], u_z], dim=-1)).float()
            alpha = (1.0 - torch.exp(-depths[n])) * (depths[n] > min_depth)
            kernel = torch.ones(1, 1, 3, 3)
            weight = F.conv2d(alpha.view(1, 1, y, x), kernel, padding=1)[0, 0].reshape(-1)
            spread = F.conv2d((rgb * alpha[:, None]).t().reshape(3, 1, y, x), kernel,
                              padding=1)[:, 0].reshape(3, -1).t()
            fill = spread / torch.clamp(weight, min=1e-12)[:, None]
            table[n] = torch.where((depths[n] > min_depth)[:, None], rgb, fill)

    def _light_depth(self, o_s: Tensor, d_s: Tensor, steps: Tensor, s_at: Tensor,
                     inv_box: tuple[float, ...]) -> Tensor:
        """Where each slab's light comes from, as s [R, S]: Z_n of the texel nearest the ray's
        (x, y) at s_at [1 | R, S], one tap a segment; steps [1 | R, S] are the slabs n."""
        r, s_n = o_s.shape[0], steps.shape[1]
        x, y = self.res_xy
        ux, uy = _ray_xy(o_s, d_s, s_at, inv_box)
        i = torch.round((ux + 1.0) * (0.5 * (x - 1))).long()
        j = torch.round((uy + 1.0) * (0.5 * (y - 1))).long()
        z_c = self.z_table[(steps * (x * y) + j * x + i).reshape(-1)].reshape(r, s_n)
        first, total = steps.to(o_s.dtype), self.n_segments
        return (first + torch.clamp((z_c - (-1.0 + 2.0 * first / total)) * (total / 2.0), 0.0,
                                    1.0)) / total

    def _depth_at(self, o_s: Tensor, d_s: Tensor, steps: Tensor, s_at: Tensor,
                  inv_box: tuple[float, ...]) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """Every slab's D [R, S] at the ray's (x, y) at s_at [R, S] and, with slab colours, its
        colour there, [3, R, S] (else None). log D is interpolated, not
        D: across a silhouette the opacity then falls within the texel, as the teacher's
        interpolated raw density does, instead of smearing over it."""
        r, s_n = o_s.shape[0], s_at.shape[1]
        x, y = self.res_xy
        ux, uy = _ray_xy(o_s, d_s, s_at, inv_box)
        (i0, i1, fx), (j0, j1, fy) = linear_corners(ux.reshape(-1), x), \
            linear_corners(uy.reshape(-1), y)
        slab = (steps * (x * y)).expand(r, s_n).reshape(-1)                    # [R S]
        taps = [(slab + j * x + i, wy * wx) for j, wy in ((j0, 1 - fy), (j1, fy))
                for i, wx in ((i0, 1 - fx), (i1, fx))]
        colours = None
        if self.shade_table is None:
            log_depth = None
            for row, weight in taps:
                term = self.log_d_table[row] * weight
                log_depth = term if log_depth is None else log_depth + term
        else:
            # One Gather of the four taps' (log D, rgb) rows, turned channels-first
            # [4, 4 taps, R S] so that the taps' weights broadcast along the leading axis (the
            # taps side by side, [R S, 4] indices, made the frame 0.66x as fast: the transpose).
            rows = torch.stack([row for row, _ in taps])                       # [4, R S]
            weights = torch.stack([weight for _, weight in taps])              # [4, R S]
            values = (self.shade_table[rows].permute(2, 0, 1) * weights[None]).sum(1)
            log_depth, colours = values[0], values[1:].reshape(3, r, s_n)
        depth = torch.clamp(torch.exp(log_depth.reshape(r, s_n)) - LOG_DEPTH_FLOOR, min=0.0)
        return depth, colours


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
        self.integral.bake(self._sigma_in_box, self.inv_box[2], vm_nodes(self.density)[2])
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
            tau, s_points, _ = self.integral.read(o_s, d_s, self.inv_box)
            sigma = tau * (n / d_norm)                       # the segment's mean density
            weights = comp.compositing_weights(tau, torch.ones_like(tau[:, :1]))
            if self.slab_colour_view is not None:
                features, prior, _ = self.slab_ray_features(o_s, d_s, background)
                return features, prior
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
