"""Built-in procedural scenes: an analytic radiance field, two camera rigs and dataset writers.

The scene is one closed-form field (``AnalyticField``) in a world frame with +z up (Blender-style),
everything inside radius ~1.5 of the origin:

    floor     softly patterned slab under the objects (z in [-1.1, -1.0], unbounded in x, y); only for
              kind="forward", where it is the back wall the forward-facing cameras look down onto
    sphere    opaque, sharp boundary (depth edges), diffuse shading plus a specular highlight
    box       opaque, rotated, high-frequency checker texture (period ~0.12 units)
    rod       opaque thin capsule, radius 0.04 (~2% of the scene's size), lying across the scene
    ellipsoid semi-transparent, low density (sigma = 2 per unit), coloured

Opaque densities are D * sigmoid(-k * sdf) with D = 150 and k = 150 per unit: the boundary is about
0.03 units thick (about one pixel of a 128-wide view), steep but smooth enough that dense quadrature
converges (1024 vs 2048 samples: max rgb difference ~0.14/255 on 128x96 views; 512 vs 2048:
~0.7/255). Each part's density is exactly 0 outside a bounding sphere (slab) where its sigmoid has
fallen below 5e-5 of its peak: that keeps ``query`` cheap and lets ``sample_mask`` tell
``render_field`` which samples can be skipped, while changing rendered colours by far less than
1/255. Colour is the density-weighted mix of the parts' colours (0.5 grey where no part has
density). All parts have view-dependent colour (a sheen term from dot(-d, light)); the sphere also
has a mirror-reflection highlight.

Rigs (``forward_rig``, ``orbit_rig``) produce ``nerdf.runtime.cameras.Camera`` lists (OpenGL axes,
c2w); ``RIG_BOUNDS`` gives their ray-parameter range [near, far] (t = camera z-depth, since ray
directions are not normalised). ``make_scene`` renders ground truth with ``render_field`` and writes

forward (LLFF layout)::

    poses_bounds.npy      [N, 17] float64: 3x5 [down, right, back | translation | (H, W, focal)]
                          row-major, then near, far (0.1 / 99.9 percentiles of the view's gt depth)
    images/000.png ...    RGB 8-bit, at the written size (hwf in poses_bounds is that size too)
    depth/000.npy ...     [H, W] float32 gt depth (camera z-depth, world units of this frame)
    masks/000.npz ...     bool [H, W] arrays "thin", "texture", "transparent", "edge"
    scene.json

orbit (Blender layout)::

    transforms_{train,val,test}.json   camera_angle_x, frames[].file_path ("./train/r_0", no
                                        extension), frames[].transform_matrix (4x4 c2w, row-major)
    train/r_0.png ...     RGBA 8-bit, straight (not premultiplied) colour, alpha = opacity, so
                          rgb * a + background * (1 - a) reproduces the composited gt.
                          NB: OpenImageIO's reader premultiplies by default; pass the config
                          attribute "oiio:UnassociatedAlpha" = 1 to read the stored values
    depth/train/r_0.npy   [H, W] float32 gt depth, as above (far where nothing is hit)
    masks/train/r_0.npz   as above
    scene.json            (val/, depth/val/, masks/val/ hold copies of the test views)

Masks (issue E measures PSNR inside them), per pixel, from the per-part compositing weights:
    thin         the rod's weight >= 0.25
    texture      the box's weight >= 0.5
    transparent  the ellipsoid's weight >= 0.1
    edge         depth discontinuity: some 4-neighbour's gt depth differs by > 4% of this pixel's
                 depth (both sides of a jump, so a 2-pixel band; silhouettes against the orbit
                 background count, since missed rays have depth far)
The masks overlap (the rod's outline is both "thin" and "edge").

scene.json: {"generator": "nerdf builtin", "version", "rig", "seed", "n_views", "width", "height",
"near", "far", "background", "kind", "n_samples", "fov_x_deg", "up", "views": [{"image", "depth",
"masks", "split"}]}; "kind" is the SceneInfo kind ("ndc" for forward, "bounded" for orbit), "up" the
up vector the rig's cameras were aimed with (forward: +y, the floor being the back wall; orbit:
+z). Poses and depths are in the generation frame, the same frame ``builtin_teacher`` answers in
(an LLFF loader that recentres/rescales must map the teacher's points the same way).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from nerdf.runtime.cameras import Camera, camera_rays, look_at
from nerdf.runtime.files import build_folder

PART_NAMES = ("floor", "sphere", "box", "rod", "ellipsoid")
MASK_NAMES = ("thin", "texture", "transparent", "edge")
RIGS = ("forward", "orbit")
# Bumped whenever the field, rigs or file layout change what make_scene writes (scene.json
# "version"), so a cache of generated scenes can tell a stale one.
SCENE_VERSION = 3
# Ray-parameter range of each rig (t = camera z-depth): the forward rig sees the floor at depth
# ~4.2 and the rod's top at ~2.7; the orbit rig (radius 4) sees a field bounded by radius 1.5.
RIG_BOUNDS = {"forward": (2.0, 5.0), "orbit": (2.5, 5.5)}
DEFAULT_BACKGROUND = (1.0, 1.0, 1.0)
FOV_X_DEG = 60.0
ORBIT_RADIUS = 4.0

OPAQUE_DENSITY = 150.0
OPAQUE_SHARPNESS = 150.0      # per world unit
CLOUD_DENSITY = 2.0
CLOUD_SHARPNESS = 20.0        # dimensionless, on the ellipsoid's normalised radius
# Beyond this many sigmoid "units" (sdf > CUTOFF / k) a part's density is < D * 5e-5 and is set
# to exactly zero; the optical depth this removes along a ray is < 1e-3.
CUTOFF = 10.0
CLOUD_CUTOFF = 10.0
ROD_BOUND_SPHERES = 6
# render_field skips the colour of samples whose compositing weight is below this
SKIP_WEIGHT = 1e-7
MASK_THRESHOLDS = {"thin": 0.25, "texture": 0.5, "transparent": 0.1}
EDGE_RELATIVE_JUMP = 0.04


class SceneError(ValueError):
    """A built-in scene request is invalid; the message names the argument at fault."""


# --------------------------------------------------------------------------------------------
# The analytic field


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class AnalyticField(torch.nn.Module):
    """The built-in scene as a closed-form radiance field (no parameters).

    Args:
        kind: "forward" (with the floor, for the forward-facing rig) or "orbit" (no floor; the
            field is bounded by radius 1.5 so the background shows behind it).
        seed: jitters part positions (+-0.03), colours (+-0.05) and the box's rotation (+-5 deg);
            seed 0 is jittered too. Deterministic.
        background: colour composited behind the field by ``render``.

    Attributes ``near``, ``far`` (the rig's bounds), ``background``, ``part_names``.
    """

    def __init__(self, kind: str = "forward", seed: int = 0,
                 background: Sequence[float] = DEFAULT_BACKGROUND) -> None:
        super().__init__()
        if kind not in RIGS:
            raise SceneError(f"AnalyticField: kind must be one of {RIGS}, got {kind!r}")
        self.kind = kind
        self.seed = int(seed)
        self.near, self.far = RIG_BOUNDS[kind]
        self.background = tuple(float(c) for c in background)
        if len(self.background) != 3:
            raise SceneError("AnalyticField: background must have 3 entries")
        self.part_names = PART_NAMES
        rng = np.random.default_rng(self.seed)

        def pos(p):
            return np.asarray(p, np.float64) + rng.uniform(-0.03, 0.03, 3)

        def col(c):
            return np.clip(np.asarray(c, np.float64) + rng.uniform(-0.05, 0.05, 3), 0.02, 0.98)

        self.light = _normalize(np.array([0.4, -0.3, 0.85]))
        self.floor_top, self.floor_bottom = -1.0, -1.1
        self.floor_colours = (col([0.85, 0.80, 0.70]), col([0.55, 0.50, 0.45]))
        self.floor_period = 1.0
        self.sphere_centre, self.sphere_radius = pos([-0.55, 0.35, -0.3]), 0.5
        self.sphere_colour = col([0.85, 0.25, 0.20])
        self.box_centre = pos([0.55, -0.25, -0.55])
        self.box_half = np.array([0.35, 0.30, 0.35])
        angle = np.deg2rad(30.0 + rng.uniform(-5.0, 5.0))
        ca, sa = np.cos(angle), np.sin(angle)
        self.box_rot = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])  # local -> world
        self.box_colours = (col([0.95, 0.93, 0.88]), col([0.10, 0.15, 0.45]))
        self.box_period = 0.12
        self.rod_a, self.rod_b = pos([-1.05, -0.5, 0.5]), pos([0.95, 0.85, 0.35])
        self.rod_radius = 0.04
        self.rod_colour = col([0.95, 0.80, 0.15])
        self.ell_centre = pos([-0.35, -0.65, 0.0])
        self.ell_axes = np.array([0.55, 0.35, 0.40])
        self.ell_colour = col([0.20, 0.75, 0.85])

        self._cache: dict = {}
        self._rod_axis = self.rod_b - self.rod_a
        self._sigma_fns = (self._floor_sigma, self._sphere_sigma, self._box_sigma,
                           self._rod_sigma, self._ellipsoid_sigma)
        self._rgb_fns = (self._floor_rgb, self._sphere_rgb, self._box_rgb, self._rod_rgb,
                         self._ellipsoid_rgb)
        # Bounding spheres (part index, centre, radius): outside them a part's sdf exceeds
        # CUTOFF / k, its density is set to exactly 0, and empty space costs a few ops per point.
        margin = CUTOFF / OPAQUE_SHARPNESS
        seg = (self.rod_b - self.rod_a) / ROD_BOUND_SPHERES
        seg_reach = 0.5 * float(np.linalg.norm(seg)) + self.rod_radius + margin
        self._bounds = [(1, self.sphere_centre, self.sphere_radius + margin),
                        (2, self.box_centre, float(np.linalg.norm(self.box_half)) + margin),
                        *[(3, self.rod_a + (i + 0.5) * seg, seg_reach)
                          for i in range(ROD_BOUND_SPHERES)],
                        (4, self.ell_centre,
                         float(self.ell_axes.max()) * (1.0 + CLOUD_CUTOFF / CLOUD_SHARPNESS))]
        self._bound_centres = np.stack([c for _, c, _ in self._bounds])
        self._bound_radii2 = np.array([r * r for _, _, r in self._bounds])
        owners = [k for k, _, _ in self._bounds]
        # bounds are listed part by part, so each part owns a contiguous run of columns
        self._bound_cols = {k: slice(owners.index(k), len(owners) - owners[::-1].index(k))
                            for k in set(owners)}

    # ---- small helpers -----------------------------------------------------------------------

    def _c(self, value, ref: Tensor) -> Tensor:
        """A scene constant as a tensor of ref's dtype and device (cached: fields are immutable)."""
        if not isinstance(value, np.ndarray):
            return torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
        key = (id(value), ref.dtype, ref.device)
        if key not in self._cache:
            # the array is kept with its tensor so that its id cannot be reused by another one
            self._cache[key] = (value, torch.as_tensor(value, dtype=ref.dtype, device=ref.device))
        return self._cache[key][1]

    @staticmethod
    def _over(base: Tensor, add: Tensor) -> Tensor:
        """base + add * (1 - base): stays in [0, 1] when both are."""
        return base + add * (1.0 - base)

    @staticmethod
    def _opaque(sdf: Tensor) -> Tensor:
        return OPAQUE_DENSITY * torch.sigmoid(-OPAQUE_SHARPNESS * sdf)

    # ---- parts. Density: x [M,3] points inside the part's bound -> sigma [M].
    # ---- Colour: x, dn [M,3] unit directions, g [M] = (1 - dot(dn, light)) / 2 in [0, 1] (the
    # ---- base of the view-dependent "sheen") -> rgb [M,3] in [0, 1].

    def _floor_sigma(self, x: Tensor) -> Tensor:
        return self._opaque(torch.maximum(x[:, 2] - self.floor_top, self.floor_bottom - x[:, 2]))

    def _floor_rgb(self, x: Tensor, dn: Tensor, g: Tensor) -> Tensor:
        w = 2.0 * math.pi / self.floor_period
        # A soft, mid-contrast pattern: the floor fills most forward views, and a hard full-frame
        # checker would dominate every PSNR; the box carries the high-frequency texture.
        m = 0.5 + 0.5 * torch.sin(w * x[:, 0]) * torch.sin(w * x[:, 1])
        c0, c1 = (self._c(c, x) for c in self.floor_colours)
        return self._over(c1 + m[:, None] * (c0 - c1), 0.15 * g.pow(4)[:, None])

    def _sphere_sigma(self, x: Tensor) -> Tensor:
        return self._opaque((x - self._c(self.sphere_centre, x)).norm(dim=-1) - self.sphere_radius)

    def _sphere_rgb(self, x: Tensor, dn: Tensor, g: Tensor) -> Tensor:
        p = x - self._c(self.sphere_centre, x)
        n = p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        light = self._c(self.light, x)
        shade = 0.35 + 0.65 * (n @ light).clamp_min(0.0)
        # mirror reflection of the viewing ray about the normal: a highlight that moves with d
        refl = dn - 2.0 * (dn * n).sum(-1, keepdim=True) * n
        spec = 0.7 * (refl @ light).clamp_min(0.0).pow(24)
        base = self._c(self.sphere_colour, x) * shade[:, None]
        return self._over(self._over(base, spec[:, None]), 0.1 * g.pow(4)[:, None])

    def _box_local(self, x: Tensor) -> Tensor:
        return (x - self._c(self.box_centre, x)) @ self._c(self.box_rot, x)  # world -> local

    def _box_sigma(self, x: Tensor) -> Tensor:
        q = self._box_local(x).abs() - self._c(self.box_half, x)
        return self._opaque(q.clamp_min(0.0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0.0))

    def _box_rgb(self, x: Tensor, dn: Tensor, g: Tensor) -> Tensor:
        p = self._box_local(x)
        w = 2.0 * math.pi / self.box_period
        # Two stripe families that cross on every face: a checker on each of the six faces.
        s1 = torch.sin(w * (p[:, 0] + p[:, 2]))
        s2 = torch.sin(w * (p[:, 1] - p[:, 2]))
        m = 0.5 + 0.5 * torch.tanh(3.0 * s1 * s2)
        c0, c1 = (self._c(c, x) for c in self.box_colours)
        return self._over(c1 + m[:, None] * (c0 - c1), 0.25 * g.pow(4)[:, None])

    def _rod_sigma(self, x: Tensor) -> Tensor:
        a, b = self.rod_a, self.rod_b
        pa = x - self._c(a, x)
        ba = self._c(self._rod_axis, x)
        h = ((pa @ ba) / float(np.dot(b - a, b - a))).clamp(0.0, 1.0)
        return self._opaque((pa - h[:, None] * ba).norm(dim=-1) - self.rod_radius)

    def _rod_rgb(self, x: Tensor, dn: Tensor, g: Tensor) -> Tensor:
        return self._over(self._c(self.rod_colour, x), 0.3 * g.pow(4)[:, None])

    def _ellipsoid_sigma(self, x: Tensor) -> Tensor:
        r = ((x - self._c(self.ell_centre, x)) / self._c(self.ell_axes, x)).norm(dim=-1)
        sigma = CLOUD_DENSITY * torch.sigmoid(-CLOUD_SHARPNESS * (r - 1.0))
        return torch.where(r < 1.0 + CLOUD_CUTOFF / CLOUD_SHARPNESS, sigma, torch.zeros_like(sigma))

    def _ellipsoid_rgb(self, x: Tensor, dn: Tensor, g: Tensor) -> Tensor:
        return self._over(self._c(self.ell_colour, x), 0.35 * g.square()[:, None])

    def _part_masks(self, x: Tensor) -> Tensor:
        """[N, P] bool: which parts' bounds contain each point."""
        centres = self._c(self._bound_centres, x)
        # |x - c|^2 < r^2 for all bounds at once, as one [B, N] addmm on the transposed points
        # (a skinny [N, 3] @ [3, B] product is several times slower on CPU)
        xt = x.T.contiguous()
        offset = ((centres * centres).sum(-1) - self._c(self._bound_radii2, x))[:, None]
        inside = torch.addmm(offset, centres, xt, alpha=-2.0) < -(xt * xt).sum(0)
        cols = []
        for k in range(len(PART_NAMES)):
            if k == 0:
                if self.kind == "forward":
                    margin = CUTOFF / OPAQUE_SHARPNESS
                    z = xt[2]
                    cols.append((z < self.floor_top + margin) & (z > self.floor_bottom - margin))
                else:
                    cols.append(torch.zeros_like(xt[0], dtype=torch.bool))
                continue
            cols.append(inside[self._bound_cols[k]].any(0))
        return torch.stack(cols, -1)

    # ---- public API --------------------------------------------------------------------------

    def sample_mask(self, rays_o: Tensor, rays_d: Tensor, near: float, far: float,
                    n_samples: int) -> Tensor:
        """Samples of ``render_field``'s grid that may have density: bool [r, S].

        Each part's bound (sphere, or the floor slab) is intersected with the rays analytically;
        a sample is marked when it lies within one sample spacing of some ray-bound interval, so
        every point ``query`` could give density is marked (unmarked ones have sigma exactly 0).
        """
        o = rays_o.to(torch.float64)
        d = rays_d.to(torch.float64)
        r, s = o.shape[0], int(n_samples)
        step = (far - near) / s
        t0s, t1s = [], []
        a = (d * d).sum(-1).clamp_min(1e-30)
        for _, centre, radius in self._bounds:
            oc = o - torch.as_tensor(centre, dtype=o.dtype, device=o.device)
            b = (d * oc).sum(-1)
            disc = b * b - a * ((oc * oc).sum(-1) - radius * radius)
            root = disc.clamp_min(0.0).sqrt()
            hit = disc > 0
            t0s.append(torch.where(hit, (-b - root) / a, torch.full_like(a, math.inf)))
            t1s.append(torch.where(hit, (-b + root) / a, torch.full_like(a, -math.inf)))
        if self.kind == "forward":
            margin = CUTOFF / OPAQUE_SHARPNESS
            lo, hi = self.floor_bottom - margin, self.floor_top + margin
            dz, oz = d[:, 2], o[:, 2]
            flat = dz.abs() < 1e-12
            dz_safe = torch.where(flat, torch.ones_like(dz), dz)
            ta, tb = (lo - oz) / dz_safe, (hi - oz) / dz_safe
            inside = (oz > lo) & (oz < hi)
            t0s.append(torch.where(flat, torch.where(inside, -math.inf, math.inf),
                                   torch.minimum(ta, tb)))
            t1s.append(torch.where(flat, torch.where(inside, math.inf, -math.inf),
                                   torch.maximum(ta, tb)))
        t0, t1 = torch.stack(t0s, -1), torch.stack(t1s, -1)          # [r, B]
        # sample j (at near + (j + 0.5) step) is in [t0, t1] iff j0 <= j < j1; pad by one
        j0 = (torch.floor((t0 - near) / step - 0.5) - 1.0).clamp(0, s)
        j1 = (torch.ceil((t1 - near) / step - 0.5) + 2.0).clamp(0, s)
        j1 = torch.maximum(j0, j1)
        counts = torch.zeros(r, s + 1, dtype=torch.int32, device=rays_o.device)
        one = torch.ones(j0.shape, dtype=torch.int32, device=rays_o.device)
        counts.scatter_add_(1, j0.long(), one)
        counts.scatter_add_(1, j1.long(), -one)
        return torch.cumsum(counts, dim=1, dtype=torch.int32)[:, :s] > 0

    @staticmethod
    def _check_points(x: Tensor, d: Tensor | None = None) -> None:
        if x.dim() != 2 or x.shape[-1] != 3 or (d is not None and d.shape != x.shape):
            got = f"{tuple(x.shape)}" + ("" if d is None else f" and {tuple(d.shape)}")
            raise SceneError(f"AnalyticField.query: x and d must both be [N, 3], got {got}")

    def query_density_parts(self, x: Tensor) -> Tensor:
        """Per-part densities: x [N, 3] -> sigma_parts [N, P] (P = len(PART_NAMES), >= 0; the
        floor column is 0 for "orbit"). Dtype and device follow x."""
        self._check_points(x)
        sigma_parts = x.new_zeros(x.shape[0], len(PART_NAMES))
        masks = self._part_masks(x)
        for k, fn in enumerate(self._sigma_fns):
            sub = masks[:, k].nonzero().squeeze(1)
            if sub.numel():
                sigma_parts[:, k].index_copy_(0, sub, fn(x.index_select(0, sub)))
        return sigma_parts

    def query_colour(self, x: Tensor, d: Tensor, sigma_parts: Tensor) -> Tensor:
        """Colour at points given their per-part densities (from ``query_density_parts``).

        Args: x [N, 3], d [N, 3] ray directions (any length, not zero), sigma_parts [N, P].
        Returns: rgb [N, 3] in [0, 1], the sigma-weighted mix of the parts' colours (0.5 where
        no part has density).
        """
        self._check_points(x, d)
        d = d.to(x.dtype)
        dn = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        g = 0.5 - 0.5 * (dn @ self._c(self.light, x))
        acc = x.new_zeros(x.shape[0], 3)
        for k, fn in enumerate(self._rgb_fns):
            sub = (sigma_parts[:, k] > 0).nonzero().squeeze(1)
            if sub.numel():
                colour = fn(x.index_select(0, sub), dn.index_select(0, sub), g.index_select(0, sub))
                acc.index_add_(0, sub, sigma_parts[:, k].index_select(0, sub)[:, None] * colour)
        total = sigma_parts.sum(-1, keepdim=True)
        rgb = torch.where(total > 0, acc / total.clamp_min(1e-30), torch.full_like(acc, 0.5))
        return rgb.clamp(0.0, 1.0)

    def query_parts(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        """Per-part densities and the mixed colour.

        Args:
            x: [N, 3] world points; d: [N, 3] ray directions (any length, not zero).
        Returns:
            sigma_parts [N, P] (see ``query_density_parts``), rgb [N, 3] in [0, 1].
        """
        self._check_points(x, d)
        sigma_parts = self.query_density_parts(x)
        return sigma_parts, self.query_colour(x, d, sigma_parts)

    def query(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        """Density and colour at points seen along directions.

        Args:
            x: [N, 3] world points; d: [N, 3] ray directions (normalised or not).
        Returns:
            sigma [N] (>= 0, per world unit), rgb [N, 3] in [0, 1]; dtype follows x.
        """
        sigma_parts, rgb = self.query_parts(x, d)
        return sigma_parts.sum(-1), rgb

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        return self.query(x, d)

    def masks(self, x: Tensor) -> dict[str, Tensor]:
        """Which points lie inside the thin, textured and transparent parts (sdf < 0).

        Args: x [N, 3]. Returns {"thin", "texture", "transparent", "opaque"}: bool [N] each
        ("opaque" = inside any opaque part). Pixel masks come from ``region_masks``.
        """
        sigma_parts = self.query_density_parts(x)
        # sigmoid(-k * sdf) > 1/2 exactly where sdf < 0
        inside = sigma_parts > x.new_tensor([OPAQUE_DENSITY, OPAQUE_DENSITY, OPAQUE_DENSITY,
                                             OPAQUE_DENSITY, CLOUD_DENSITY]) * 0.5
        return {"thin": inside[:, 3], "texture": inside[:, 2], "transparent": inside[:, 4],
                "opaque": inside[:, :4].any(-1)}

    def render(self, rays_o: Tensor, rays_d: Tensor, n_samples: int = 1024,
               parts: bool = False) -> dict[str, Tensor]:
        """``render_field`` with this field's near, far and background."""
        return render_field(self, rays_o, rays_d, self.near, self.far, n_samples,
                            self.background, parts=parts)


def builtin_teacher(rig: str = "forward", seed: int = 0,
                    background: Sequence[float] = DEFAULT_BACKGROUND) -> AnalyticField:
    """The exact field of the built-in scene for a rig ("forward" or "orbit"), for distillation."""
    if rig not in RIGS:
        raise SceneError(f"builtin_teacher: rig must be one of {RIGS}, got {rig!r}")
    return AnalyticField(rig, seed, background)


# --------------------------------------------------------------------------------------------
# Dense quadrature


def render_field(field, rays_o, rays_d, near: float, far: float, n_samples: int = 1024,
                 background: Sequence[float] = DEFAULT_BACKGROUND, chunk: int = 1024,
                 parts: bool = False) -> dict[str, Tensor]:
    """Volume-render a field by dense midpoint quadrature on t in [near, far].

    Samples sit at bin centres t_j = near + (j + 0.5) (far - near) / S; a sample's segment length
    is delta = (far - near) / S * |d| (rays_d is not normalised, so t is camera z-depth for pinhole
    rays). Transmittance is exp(-exclusive cumsum(sigma * delta)).

    A field may offer ``sample_mask(rays_o [r,3], rays_d [r,3], near, far, S) -> bool [r, S]``,
    a promise that its density is exactly 0 at the unmarked samples; those are then not queried
    (the result is the dense quadrature's, only cheaper). Other fields are queried everywhere.
    A field with ``query_density_parts(x) -> [M,P]`` and ``query_colour(x, d, sigma_parts)`` is
    asked for colour only at samples whose weight exceeds SKIP_WEIGHT (1e-7), which changes the
    colour by less than S * 1e-7 (1e-4 for S = 1024).

    Args:
        field: has ``query(x [M,3], d [M,3]) -> (sigma [M], rgb [M,3])``; with parts=True it must
            have ``query_parts`` (-> sigma_parts [M,P], rgb [M,3]).
        rays_o, rays_d: [R, 3] tensors or arrays (arrays become float32 tensors).
        chunk: rays per field call (bounds memory to ~chunk * S points).
    Returns:
        {"rgb" [R,3] over the background, "depth" [R] = sum(w t) + (1 - opacity) far,
         "opacity" [R] = sum(w)}; with parts=True also "parts" [R,P], each part's share of the
        weights (sum over P equals opacity). Dtype follows rays_o.
    """
    if not far > near:
        raise SceneError(f"render_field: far ({far}) must exceed near ({near})")
    if int(n_samples) < 1:
        raise SceneError(f"render_field: n_samples must be >= 1, got {n_samples}")
    rays_o = rays_o if torch.is_tensor(rays_o) else torch.as_tensor(np.asarray(rays_o, np.float32))
    rays_d = torch.as_tensor(rays_d, dtype=rays_o.dtype, device=rays_o.device)
    if rays_o.dim() != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise SceneError(f"render_field: rays_o and rays_d must both be [R, 3], "
                         f"got {tuple(rays_o.shape)} and {tuple(rays_d.shape)}")
    s = int(n_samples)
    step = (far - near) / s
    t = near + (torch.arange(s, dtype=rays_o.dtype, device=rays_o.device) + 0.5) * step
    bg = torch.as_tensor(background, dtype=rays_o.dtype, device=rays_o.device)
    mask_fn = getattr(field, "sample_mask", None)
    split = all(hasattr(field, k) for k in ("query_density_parts", "query_colour"))
    out = {"rgb": [], "depth": [], "opacity": []}
    if parts:
        out["parts"] = []
    with torch.no_grad():
        for start in range(0, rays_o.shape[0], chunk):
            o, d = rays_o[start:start + chunk], rays_d[start:start + chunk]
            r = o.shape[0]
            if mask_fn is not None:
                flat = mask_fn(o, d, near, far, s).view(-1).nonzero().squeeze(1)
            else:
                flat = torch.arange(r * s, device=o.device)
            ray_id = torch.div(flat, s, rounding_mode="floor")
            # index_select: much cheaper than advanced indexing on CPU
            d_q = d.index_select(0, ray_id)
            t_q = t.index_select(0, flat - ray_id * s)
            x = o.index_select(0, ray_id) + t_q[:, None] * d_q
            if split:
                sigma_parts = field.query_density_parts(x)
                sigma = sigma_parts.sum(-1)
            elif parts:
                sigma_parts, rgb = field.query_parts(x, d_q)
                sigma = sigma_parts.sum(-1)
            else:
                sigma, rgb = field.query(x, d_q)
            seg = (step * d.norm(dim=-1)).index_select(0, ray_id)
            tau = sigma * seg
            # Compositing over the queried samples only (the others have tau = 0, so they leave T
            # unchanged and get zero weight). The exclusive cumsum runs in float64 over all rays'
            # samples at once; subtracting each ray's starting value restarts it per ray.
            tau64 = tau.to(torch.float64)
            # shifted inclusive cumsum, not cumsum - tau (cancellation after an opaque sample)
            exclusive = torch.cat([tau64.new_zeros(1), torch.cumsum(tau64, 0)[:-1]])
            count = torch.bincount(ray_id, minlength=r)
            first = (torch.cumsum(count, 0) - count).clamp_max(max(flat.numel() - 1, 0))
            if flat.numel():
                exclusive = exclusive - exclusive.index_select(0, first).index_select(0, ray_id)
            w_q = (torch.exp(-exclusive) * -torch.expm1(-tau64)).to(o.dtype)
            opacity = o.new_zeros(r).index_add_(0, ray_id, w_q)
            out["depth"].append(o.new_zeros(r).index_add_(0, ray_id, w_q * t_q)
                                + (1.0 - opacity) * far)
            out["opacity"].append(opacity)
            if split:
                # colour only where it can show: the skipped weights sum to < S * SKIP_WEIGHT
                keep = (w_q > SKIP_WEIGHT).nonzero().squeeze(1)
                rgb = field.query_colour(x.index_select(0, keep), d_q.index_select(0, keep),
                                         sigma_parts.index_select(0, keep))
                colour = o.new_zeros(r, 3).index_add_(
                    0, ray_id.index_select(0, keep), w_q.index_select(0, keep)[:, None] * rgb)
            else:
                colour = o.new_zeros(r, 3).index_add_(0, ray_id, w_q[:, None] * rgb)
            out["rgb"].append(colour + (1.0 - opacity)[:, None] * bg)
            if parts:
                share = sigma_parts / sigma.clamp_min(1e-30)[:, None]
                out["parts"].append(o.new_zeros(r, share.shape[1]).index_add_(
                    0, ray_id, w_q[:, None] * share))
    return {k: torch.cat(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------------
# Rigs


def _camera(c2w: np.ndarray, width: int, height: int, name: str) -> Camera:
    focal = 0.5 * width / math.tan(0.5 * math.radians(FOV_X_DEG))
    return Camera(c2w, focal, focal, width / 2.0, height / 2.0, width, height, name)


# Largest side of a generated view: each view is rendered by quadrature in memory, and past this
# size a single frame needs tens of GB (100000x100000 was a MemoryError, an internal error).
MAX_VIEW_SIDE = 4096


def _check_rig_args(where: str, n_views: int, width: int, height: int) -> None:
    for key, value in (("n_views", n_views), ("width", width), ("height", height)):
        if int(value) != value or int(value) < 1:
            raise SceneError(f"{where}: {key} must be a positive integer, got {value!r}")
    for key, value in (("width", width), ("height", height)):
        if value > MAX_VIEW_SIDE:
            raise SceneError(f"{where}: {key} {value} exceeds the limit of {MAX_VIEW_SIDE} pixels")


def forward_rig(n_views: int, width: int, height: int, seed: int = 0) -> list[Camera]:
    """LLFF-like forward-facing cameras: a two-turn elliptical spiral (0.45 x 0.3 units) in the
    plane z ~ 3.2, all looking at (0, 0, -0.5) down -z (rotations under ~8 deg), world +y up,
    60 deg horizontal fov. Bounds: RIG_BOUNDS["forward"]. Returns n_views Cameras named 000...
    """
    _check_rig_args("forward_rig", n_views, width, height)
    rng = np.random.default_rng([int(seed), 1])
    cams = []
    for i in range(n_views):
        frac = (i + 0.5) / n_views
        theta = 4.0 * math.pi * frac
        radius = 0.35 + 0.65 * frac
        eye = np.array([0.45 * radius * math.cos(theta), 0.30 * radius * math.sin(theta),
                        3.2 + 0.05 * math.sin(2.0 * theta)]) + rng.uniform(-0.02, 0.02, 3)
        target = np.array([0.0, 0.0, -0.5]) + rng.uniform(-0.05, 0.05, 3)
        cams.append(_camera(look_at(eye, target, np.array([0.0, 1.0, 0.0])), width, height,
                            f"{i:03d}"))
    return cams


def orbit_rig(n_views: int, width: int, height: int, seed: int = 0) -> list[Camera]:
    """Blender-style 360 cameras on the upper hemisphere (world +z up) at radius 4 looking at the
    origin: golden-angle azimuths, elevations spread over [15, 60] deg, 60 deg horizontal fov.
    Bounds: RIG_BOUNDS["orbit"]. Returns n_views Cameras named r_0...
    """
    _check_rig_args("orbit_rig", n_views, width, height)
    rng = np.random.default_rng([int(seed), 2])
    golden = math.pi * (3.0 - math.sqrt(5.0))
    offset = rng.uniform(0.0, 2.0 * math.pi)
    cams = []
    for i in range(n_views):
        azimuth = offset + golden * i + rng.uniform(-0.05, 0.05)
        elevation = math.radians(15.0 + 45.0 * ((i * 0.618034 + 0.25) % 1.0)
                                 + rng.uniform(-2.0, 2.0))
        eye = ORBIT_RADIUS * np.array([math.cos(elevation) * math.cos(azimuth),
                                       math.cos(elevation) * math.sin(azimuth),
                                       math.sin(elevation)])
        cams.append(_camera(look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0])), width,
                            height, f"r_{i}"))
    return cams


def rig_bounds(rig: str) -> tuple[float, float]:
    """(near, far) ray-parameter range of a rig."""
    if rig not in RIGS:
        raise SceneError(f"rig_bounds: rig must be one of {RIGS}, got {rig!r}")
    return RIG_BOUNDS[rig]


# --------------------------------------------------------------------------------------------
# Masks, LLFF pose encoding, image writing


def region_masks(parts: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pixel evaluation regions of one view.

    Args:
        parts: [H, W, P] per-part compositing weights (render_field(..., parts=True)["parts"]).
        depth: [H, W] gt depth.
    Returns:
        {"thin", "texture", "transparent", "edge"}: bool [H, W] each (see the module docstring).
    """
    parts = np.asarray(parts)
    depth = np.asarray(depth, np.float64)
    out = {
        "thin": parts[..., PART_NAMES.index("rod")] >= MASK_THRESHOLDS["thin"],
        "texture": parts[..., PART_NAMES.index("box")] >= MASK_THRESHOLDS["texture"],
        "transparent": parts[..., PART_NAMES.index("ellipsoid")] >= MASK_THRESHOLDS["transparent"],
    }
    jump = np.zeros_like(depth)
    dy = np.abs(np.diff(depth, axis=0))
    dx = np.abs(np.diff(depth, axis=1))
    jump[1:] = np.maximum(jump[1:], dy)
    jump[:-1] = np.maximum(jump[:-1], dy)
    jump[:, 1:] = np.maximum(jump[:, 1:], dx)
    jump[:, :-1] = np.maximum(jump[:, :-1], dx)
    # both sides of a discontinuity are marked (a 2-pixel band), no further dilation
    out["edge"] = jump > EDGE_RELATIVE_JUMP * np.maximum(depth, 1e-9)
    return out


def llff_row(cam: Camera, near: float, far: float) -> np.ndarray:
    """One poses_bounds.npy row [17]: 3x5 [down, right, back | t | (H, W, focal)] row-major,
    then near, far. Stored columns are -c2w[:,1], c2w[:,0], c2w[:,2] of the OpenGL c2w."""
    r = cam.c2w[:3, :3]
    mat = np.stack([-r[:, 1], r[:, 0], r[:, 2], cam.c2w[:3, 3],
                    [cam.height, cam.width, cam.fx]], axis=1)
    return np.concatenate([mat.reshape(-1), [near, far]])


def llff_row_to_c2w(row: np.ndarray) -> np.ndarray:
    """Inverse of llff_row's pose part: [17] -> OpenGL c2w [4, 4]."""
    mat = np.asarray(row, np.float64)[:15].reshape(3, 5)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = mat[:, 1], -mat[:, 0], mat[:, 2], mat[:, 3]
    return c2w


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_png(path: Path, img: np.ndarray) -> None:
    """Write an [H, W, C] float image in [0, 1] (C = 3 or 4) as an 8-bit PNG with OpenImageIO."""
    import OpenImageIO as oiio

    data = np.ascontiguousarray(_to_uint8(img))
    h, w, c = data.shape
    spec = oiio.ImageSpec(w, h, c, "uint8")
    # Our alpha images hold straight colour; without this OIIO treats the buffer as premultiplied
    # and divides it by alpha on the way to the PNG.
    spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise SceneError(f"{path}: OpenImageIO cannot create a PNG writer ({oiio.geterror()})")
    try:
        if not out.open(str(path), spec) or not out.write_image(data):
            raise SceneError(f"{path}: writing the image failed ({out.geterror()})")
    finally:
        out.close()


# --------------------------------------------------------------------------------------------
# Dataset writer


def _render_view(field: AnalyticField, cam: Camera, near: float, far: float, n_samples: int,
                 background) -> dict[str, np.ndarray]:
    o, d = camera_rays(cam)
    res = render_field(field, torch.from_numpy(o), torch.from_numpy(d), near, far, n_samples,
                       background, parts=True)
    shape = (cam.height, cam.width)
    return {"rgb": res["rgb"].numpy().reshape(*shape, 3),
            "depth": res["depth"].numpy().reshape(shape).astype(np.float32),
            "opacity": res["opacity"].numpy().reshape(shape),
            "parts": res["parts"].numpy().reshape(*shape, -1)}


def _write_aux(out_dir: Path, stem: str, view: dict) -> tuple[str, str]:
    depth_rel, mask_rel = f"depth/{stem}.npy", f"masks/{stem}.npz"
    for rel in (depth_rel, mask_rel):
        (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
    np.save(out_dir / depth_rel, view["depth"])
    np.savez_compressed(out_dir / mask_rel, **region_masks(view["parts"], view["depth"]))
    return depth_rel, mask_rel


def make_scene(out_dir, rig: str = "forward", n_views: int = 30, width: int = 128,
               height: int = 96, seed: int = 0, n_samples: int = 1024,
               background: Sequence[float] = DEFAULT_BACKGROUND, threads: int | None = 1) -> dict:
    """Render the built-in scene with a rig and write it as an LLFF (forward) or Blender (orbit)
    dataset into out_dir (layout in the module docstring). Deterministic per seed.

    threads: torch intra-op threads while rendering (restored afterwards; None leaves torch's
    setting). The default is 1: the quadrature is many mid-sized ops, and on a busy 2-core machine
    two intra-op threads were measured 10x+ slower than one (spinning workers), while on an idle
    one they gain well under 2x.

    Returns the scene.json dictionary plus "out_dir" and "seconds" (generation time).
    """
    if rig not in RIGS:
        raise SceneError(f"make_scene: rig must be one of {RIGS}, got {rig!r}")
    if threads is not None and (int(threads) != threads or threads < 1):
        raise SceneError(f"make_scene: threads must be a positive integer or None, got {threads!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir())
                                                      and not (out_dir / "scene.json").is_file())):
        raise SceneError(f"{out_dir}: exists and is not a built-in scene folder; give a new or "
                         f"empty folder (an earlier scene there is replaced)")
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    # All or nothing: the scene is written into a temporary folder beside out_dir and renamed
    # over it only when every file is complete (a full disk or a kill leaves no partial scene).
    try:
        info = build_folder(out_dir, lambda tmp: _make_scene(tmp, rig, n_views, width, height,
                                                             seed, n_samples, background))
    finally:
        torch.set_num_threads(previous)
    return {**info, "out_dir": str(out_dir)}


def _make_scene(out_dir: Path, rig: str, n_views: int, width: int, height: int, seed: int,
                n_samples: int, background: Sequence[float]) -> dict:
    start = time.perf_counter()
    field = AnalyticField(rig, seed, background)
    near, far = RIG_BOUNDS[rig]
    cams = (forward_rig if rig == "forward" else orbit_rig)(n_views, width, height, seed)
    if int(n_samples) != n_samples or n_samples < 1:
        raise SceneError(f"make_scene: n_samples must be a positive integer, got {n_samples!r}")
    out_dir.mkdir(parents=True, exist_ok=True)  # only once the arguments are known to be good
    views = []
    if rig == "forward":
        (out_dir / "images").mkdir(exist_ok=True)
        rows = []
        for cam in cams:
            view = _render_view(field, cam, near, far, n_samples, field.background)
            image_rel = f"images/{cam.name}.png"
            write_png(out_dir / image_rel, view["rgb"])
            depth_rel, mask_rel = _write_aux(out_dir, cam.name, view)
            lo, hi = np.percentile(view["depth"], [0.1, 99.9])
            rows.append(llff_row(cam, float(lo), float(hi)))
            views.append({"image": image_rel, "depth": depth_rel, "masks": mask_rel,
                          "split": "all"})
        np.save(out_dir / "poses_bounds.npy", np.stack(rows))
    else:
        n_train = max(1, math.ceil(2 * n_views / 3)) if n_views > 1 else 1
        splits = {"train": list(range(n_train)), "test": list(range(n_train, n_views))}
        frames = {"train": [], "test": [], "val": []}
        for split, ids in splits.items():
            (out_dir / split).mkdir(exist_ok=True)
            for j, i in enumerate(ids):
                cam = cams[i]
                view = _render_view(field, cam, near, far, n_samples, field.background)
                alpha = view["opacity"][..., None]
                bg = np.asarray(field.background)
                # straight colour: (composited - bg * (1 - a)) / a, so loaders can re-composite
                straight = np.where(alpha > 1e-6, (view["rgb"] - bg * (1.0 - alpha))
                                    / np.maximum(alpha, 1e-6), 0.0)
                stem = f"{split}/r_{j}"
                write_png(out_dir / f"{stem}.png", np.concatenate([straight, alpha], -1))
                depth_rel, mask_rel = _write_aux(out_dir, stem, view)
                frames[split].append({"file_path": f"./{stem}",
                                      "transform_matrix": cam.c2w.tolist()})
                views.append({"image": f"{stem}.png", "depth": depth_rel, "masks": mask_rel,
                              "split": split})
        # val: copies of the test views (Blender datasets ship all three files)
        (out_dir / "val").mkdir(exist_ok=True)
        for j, frame in enumerate(frames["test"]):
            for rel in ("{}/r_%d.png", "depth/{}/r_%d.npy", "masks/{}/r_%d.npz"):
                dest = out_dir / (rel.format("val") % j)
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(out_dir / (rel.format("test") % j), dest)
            frames["val"].append({"file_path": f"./val/r_{j}",
                                  "transform_matrix": frame["transform_matrix"]})
        angle_x = 2.0 * math.atan(0.5 * width / cams[0].fx)
        for split in ("train", "val", "test"):
            with open(out_dir / f"transforms_{split}.json", "w") as f:
                json.dump({"camera_angle_x": angle_x, "frames": frames[split]}, f, indent=2)
    info = {"generator": "nerdf builtin", "version": SCENE_VERSION, "rig": rig, "seed": int(seed),
            "n_views": int(n_views),
            "width": int(width), "height": int(height), "near": near, "far": far,
            "background": list(field.background), "kind": "ndc" if rig == "forward" else "bounded",
            "n_samples": int(n_samples), "fov_x_deg": FOV_X_DEG,
            "up": [0.0, 1.0, 0.0] if rig == "forward" else [0.0, 0.0, 1.0], "views": views}
    with open(out_dir / "scene.json", "w") as f:
        json.dump(info, f, indent=2)
    return {**info, "out_dir": str(out_dir), "seconds": time.perf_counter() - start}
