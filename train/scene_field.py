"""The built-in scene's analytic radiance field (torch), and ``render_field``, the dense
quadrature that renders its ground truth.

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

``builtin_teacher`` hands the field to distillation as the exact teacher; it answers in the
generation frame the rigs' cameras (``scene_rigs``) and the written datasets (``scenes``) use.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from nerdf.train.scene_rigs import RIG_BOUNDS, RIGS, SceneError

PART_NAMES = ("floor", "sphere", "box", "rod", "ellipsoid")
DEFAULT_BACKGROUND = (1.0, 1.0, 1.0)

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
    rays_o, rays_d = _as_rays(rays_o, rays_d)
    s = int(n_samples)
    step = (far - near) / s
    t = near + (torch.arange(s, dtype=rays_o.dtype, device=rays_o.device) + 0.5) * step
    bg = torch.as_tensor(background, dtype=rays_o.dtype, device=rays_o.device)
    split = all(hasattr(field, k) for k in ("query_density_parts", "query_colour"))
    out = {"rgb": [], "depth": [], "opacity": []}
    if parts:
        out["parts"] = []
    with torch.no_grad():
        for start in range(0, rays_o.shape[0], chunk):
            got = _render_chunk(field, rays_o[start:start + chunk], rays_d[start:start + chunk],
                                t, step=step, near=near, far=far, bg=bg, split=split, parts=parts)
            for k, v in got.items():
                out[k].append(v)
    return {k: torch.cat(v) for k, v in out.items()}


def _as_rays(rays_o, rays_d) -> tuple[Tensor, Tensor]:
    """rays_o, rays_d as [R, 3] tensors of one dtype and device (arrays become float32)."""
    rays_o = rays_o if torch.is_tensor(rays_o) else torch.as_tensor(np.asarray(rays_o, np.float32))
    rays_d = torch.as_tensor(rays_d, dtype=rays_o.dtype, device=rays_o.device)
    if rays_o.dim() != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise SceneError(f"render_field: rays_o and rays_d must both be [R, 3], "
                         f"got {tuple(rays_o.shape)} and {tuple(rays_d.shape)}")
    return rays_o, rays_d


def _render_chunk(field, o: Tensor, d: Tensor, t: Tensor, *, step: float, near: float,
                  far: float, bg: Tensor, split: bool, parts: bool) -> dict[str, Tensor]:
    """One chunk of rays' {"rgb", "depth", "opacity"} (and "parts"), as ``render_field``'s."""
    r, s = o.shape[0], t.shape[0]
    flat, ray_id = _queried_samples(field, o, d, near, far, s)
    # index_select: much cheaper than advanced indexing on CPU
    d_q = d.index_select(0, ray_id)
    t_q = t.index_select(0, flat - ray_id * s)
    x = o.index_select(0, ray_id) + t_q[:, None] * d_q
    sigma, sigma_parts, rgb = _query_samples(field, x, d_q, split, parts)
    seg = (step * d.norm(dim=-1)).index_select(0, ray_id)
    w_q = _ray_weights(sigma * seg, ray_id, r).to(o.dtype)
    opacity = o.new_zeros(r).index_add_(0, ray_id, w_q)
    got = {"depth": o.new_zeros(r).index_add_(0, ray_id, w_q * t_q) + (1.0 - opacity) * far,
           "opacity": opacity}
    if split:
        # colour only where it can show: the skipped weights sum to < S * SKIP_WEIGHT
        keep = (w_q > SKIP_WEIGHT).nonzero().squeeze(1)
        rgb = field.query_colour(x.index_select(0, keep), d_q.index_select(0, keep),
                                 sigma_parts.index_select(0, keep))
        colour = o.new_zeros(r, 3).index_add_(
            0, ray_id.index_select(0, keep), w_q.index_select(0, keep)[:, None] * rgb)
    else:
        colour = o.new_zeros(r, 3).index_add_(0, ray_id, w_q[:, None] * rgb)
    got["rgb"] = colour + (1.0 - opacity)[:, None] * bg
    if parts:
        share = sigma_parts / sigma.clamp_min(1e-30)[:, None]
        got["parts"] = o.new_zeros(r, share.shape[1]).index_add_(0, ray_id, w_q[:, None] * share)
    return got


def _queried_samples(field, o: Tensor, d: Tensor, near: float, far: float,
                     s: int) -> tuple[Tensor, Tensor]:
    """(flat indices into the chunk's [r, S] samples to query, the ray of each): those the
    field's ``sample_mask`` marks where it has one, else all."""
    mask_fn = getattr(field, "sample_mask", None)
    if mask_fn is not None:
        flat = mask_fn(o, d, near, far, s).view(-1).nonzero().squeeze(1)
    else:
        flat = torch.arange(o.shape[0] * s, device=o.device)
    return flat, torch.div(flat, s, rounding_mode="floor")


def _query_samples(field, x: Tensor, d_q: Tensor, split: bool,
                   parts: bool) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """(sigma [M], sigma_parts [M, P] or None, rgb [M, 3], or None for a split field, whose
    colour is asked for later at the samples that show)."""
    if split:
        sigma_parts = field.query_density_parts(x)
        return sigma_parts.sum(-1), sigma_parts, None
    if parts:
        sigma_parts, rgb = field.query_parts(x, d_q)
        return sigma_parts.sum(-1), sigma_parts, rgb
    sigma, rgb = field.query(x, d_q)
    return sigma, None, rgb


def _ray_weights(tau: Tensor, ray_id: Tensor, r: int) -> Tensor:
    """Compositing weights (float64) of the queried samples, from their optical depths tau."""
    # Compositing over the queried samples only (the others have tau = 0, so they leave T
    # unchanged and get zero weight). The exclusive cumsum runs in float64 over all rays'
    # samples at once; subtracting each ray's starting value restarts it per ray.
    tau64 = tau.to(torch.float64)
    # shifted inclusive cumsum, not cumsum - tau (cancellation after an opaque sample)
    exclusive = torch.cat([tau64.new_zeros(1), torch.cumsum(tau64, 0)[:-1]])
    count = torch.bincount(ray_id, minlength=r)
    first = (torch.cumsum(count, 0) - count).clamp_max(max(ray_id.numel() - 1, 0))
    if ray_id.numel():
        exclusive = exclusive - exclusive.index_select(0, first).index_select(0, ray_id)
    return torch.exp(-exclusive) * -torch.expm1(-tau64)
