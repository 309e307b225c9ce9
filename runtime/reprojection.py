"""Reuse across the frames of a camera path: reproject the previous frame, render only what it
cannot give (numpy; the network runs on the untrusted pixels alone).

A NeRDF renders a depth with every pixel, so each pixel of the previous frame is a surface point
X = o + t d with a colour. For the next camera:

1. Splat: every previous point is projected into the new camera; a z-buffer keeps the nearest
   per new pixel. That gives the new frame's depth where the previous frame saw the surface.
2. Gather: each new pixel centre is lifted to that depth, projected back into the previous
   frame and its colour, depth and opacity sampled bilinearly.
3. Trust: a pixel is reused only when
   - a point landed in it or a neighbour (no disocclusion),
   - the four previous pixels it samples lie on one surface, and that surface is where it was
     lifted to. Both are judged in pixels, not in depth: a depth difference moves the sampled
     position by (its parallax) x (the relative difference), where the parallax, the pixels one
     unit of relative depth moves a point between the two cameras, is measured per pixel. So a
     small camera step tolerates large depth differences (a static camera all of them), and a
     long one tolerates few. The spread of the four depths and the lifted depth's mismatch must
     each move the sample by at most ``pixel_tolerance``,
   - their opacities agree within ``opacity_tolerance`` and reach ``opaque``: the geometry is
     the depth of the visible mass (``surface_depth``: the background's share, which the model
     places at the far bound, taken out), and a pixel that is mostly background, or a soft
     silhouette that blends two surfaces, has no single depth to reproject,
   - its colour was evaluated from a direction within ``max_angle_deg`` of the new one (a
     view-dependent highlight moves with the eye), and
   - it was evaluated at most ``max_age`` frames ago (bilinear sampling blurs a little each
     time it is repeated).
   Everything else is rendered by the network.
4. Bound: when more than ``max_fresh`` of the pixels are untrusted, the frame is rendered whole
   (a cut, a fast turn), as is the first frame and any change of intrinsics or size. A path
   that keeps failing (steps too long for reuse) stops paying for the attempt: after a failed
   frame the next 1, 2, 4, ... up to ``max_backoff`` frames are rendered whole without one.

For an unchanged camera every pixel maps onto itself: the frame is the previous one exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .cameras import Camera, pixel_grid, rays_for_pixels


@dataclass(frozen=True)
class ReuseSettings:
    pixel_tolerance: float = 0.25   # pixels a depth edge or mismatch may move a reused sample
    max_angle_deg: float = 1.0      # view direction change allowed since the colour was evaluated
    max_age: int = 4                # frames a colour may be carried before it is evaluated again
    max_fresh: float = 0.6          # above this fraction of untrusted pixels: a full frame
    opacity_tolerance: float = 0.05  # opacity spread of the four previous pixels sampled
    opaque: float = 0.5             # opacity a reused pixel's four previous pixels must reach
    max_backoff: int = 8            # frames rendered whole without an attempt after failures
    empty: float = 0.02             # opacity below which a pixel is background (no surface)


@dataclass
class _Frame:
    cam: Camera
    rgb: np.ndarray       # [H, W, 3]
    depth: np.ndarray     # [H, W] ray parameter t (rays_d has camera z = -1: t is camera depth)
    opacity: np.ndarray   # [H, W]
    eye: np.ndarray       # [H, W, 3] camera centre each colour was evaluated from
    age: np.ndarray       # [H, W] frames since each colour was evaluated
    rays: tuple[np.ndarray, np.ndarray] | None = None   # its pixel rays, when already made


@dataclass
class ReuseStats:
    frames: int = 0
    full_frames: int = 0
    pixels: int = 0
    evaluated: int = 0
    per_frame: list = field(default_factory=list)   # fraction evaluated, per frame

    @property
    def evaluated_fraction(self) -> float:
        return self.evaluated / self.pixels if self.pixels else 1.0

    def to_dict(self) -> dict:
        return {"frames": self.frames, "full_frames": self.full_frames,
                "evaluated_fraction": self.evaluated_fraction,
                "per_frame_evaluated": [round(x, 4) for x in self.per_frame]}


def _same_intrinsics(a: Camera, b: Camera) -> bool:
    return (a.width, a.height) == (b.width, b.height) and np.allclose(
        (a.fx, a.fy, a.cx, a.cy), (b.fx, b.fy, b.cx, b.cy))


def _project(cam: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points [N, 3] -> pixel u, v and camera depth z (> 0 in front) in ``cam``."""
    w2c = np.linalg.inv(cam.c2w)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = -pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.fx * pc[:, 0] / z + cam.cx
        v = -cam.fy * pc[:, 1] / z + cam.cy
    return u, v, z


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray):
    """Samples of image [H, W, C] at pixel coordinates (centres at +0.5), with the four corner
    indices and weights, for in-bounds u, v."""
    h, w = image.shape[:2]
    x = np.clip(u - 0.5, 0.0, w - 1.0)
    y = np.clip(v - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    corners = [(y0, x0), (y0, x1), (y1, x0), (y1, x1)]
    weights = [(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]
    value = sum(wt * image[r, c] for wt, (r, c) in zip(weights, corners))
    return value, corners


def surface_depth(depth: np.ndarray, opacity: np.ndarray, far: float | None) -> np.ndarray:
    """The depth of a pixel's visible mass: the model's depth is the expectation over the ray
    with the background's share (1 - opacity) placed at the scene's far bound
    (train/rayspace.py: t_background), so (depth - (1 - opacity) far) / opacity removes it.
    A pixel that is mostly background keeps its depth (it is reused only among its like)."""
    if far is None:
        return depth
    with np.errstate(divide="ignore", invalid="ignore"):
        mass = (depth - (1.0 - opacity) * far) / opacity
    return np.where(opacity > 0.05, np.clip(mass, 1e-6, None), depth).astype(np.float32)


class FrameReuse:
    """Render the cameras of a path in order, reusing what the previous frame can give.

        reuse = FrameReuse(model)
        for cam in path:
            out = reuse.render(cam)        # {"rgb", "depth", "opacity"} like render_camera
        reuse.stats.evaluated_fraction

    ``model`` needs render_camera(cam, chunk) and render_rays(o, d, chunk) (a NerdfModel that
    evaluates single rays; a frame model, upsample > 1, always renders whole frames).
    """

    def __init__(self, model, settings: ReuseSettings | None = None, chunk: int = 8192) -> None:
        self.model = model
        self.settings = settings or ReuseSettings()
        self.chunk = chunk
        self.previous: _Frame | None = None
        self.stats = ReuseStats()
        self._backoff = 0    # frames to skip after the next failure
        self._skip = 0       # frames still to render whole without trying
        self.per_ray = getattr(model, "upsample", 1) == 1
        scene = getattr(model, "scene", None)
        self.far = float(scene.far) if scene is not None and hasattr(scene, "far") else None

    def _full(self, cam: Camera) -> dict[str, np.ndarray]:
        out = self.model.render_camera(cam, chunk=self.chunk)
        h, w = cam.height, cam.width
        # Staggered ages: after a full frame about 1 / max_age of the pixels expire each frame,
        # instead of all of them together max_age frames later (an even frame time).
        age = (np.arange(h * w, dtype=np.int64) * 7919) % max(1, self.settings.max_age)
        self.previous = _Frame(cam, out["rgb"], out["depth"], out["opacity"],
                               np.broadcast_to(cam.c2w[:3, 3], (h, w, 3)).copy(),
                               age.reshape(h, w).astype(np.int32))
        self._count(cam, h * w, full=True)
        return out

    def _count(self, cam: Camera, evaluated: int, full: bool) -> None:
        n = cam.width * cam.height
        self.stats.frames += 1
        self.stats.full_frames += int(full)
        self.stats.pixels += n
        self.stats.evaluated += evaluated
        self.stats.per_frame.append(evaluated / n)

    def render(self, cam: Camera) -> dict[str, np.ndarray]:
        """The frame of ``cam`` ({"rgb", "depth", "opacity"}), reusing the previous one's pixels
        where they can be trusted."""
        prev = self.previous
        if prev is None or not self.per_ray or not _same_intrinsics(prev.cam, cam):
            return self._full(cam)
        if self._skip > 0:
            self._skip -= 1
            return self._full(cam)
        s = self.settings
        h, w = cam.height, cam.width
        n = h * w
        u0, v0 = pixel_grid(w, h)
        prev_surface = surface_depth(prev.depth, prev.opacity, self.far)
        z_new = self._splat(prev, prev_surface, cam, u0, v0)
        on, dn = rays_for_pixels(cam, u0.ravel(), v0.ravel())
        (rgb, depth, opacity, eye, age), trusted = self._reused_pixels(prev, prev_surface, cam,
                                                                       on, dn, z_new)

        # 3./4. render what cannot be trusted, or the whole frame past the bound
        fresh = np.flatnonzero(~trusted)
        if fresh.size > s.max_fresh * n:
            self._backoff = min(s.max_backoff, max(1, 2 * self._backoff))
            self._skip = self._backoff
            return self._full(cam)
        self._backoff = 0
        if fresh.size:
            out = self.model.render_rays(on[fresh], dn[fresh], chunk=self.chunk)
            rgb[fresh], depth[fresh], opacity[fresh] = out["rgb"], out["depth"], out["opacity"]
            eye[fresh], age[fresh] = cam.c2w[:3, 3], 0
        frame = _Frame(cam, rgb.reshape(h, w, 3), depth.reshape(h, w), opacity.reshape(h, w),
                       eye.reshape(h, w, 3), age.reshape(h, w), rays=(on, dn))
        self.previous = frame
        self._count(cam, int(fresh.size), full=False)
        return {"rgb": frame.rgb, "depth": frame.depth, "opacity": frame.opacity}

    def _splat(self, prev: _Frame, prev_surface: np.ndarray, cam: Camera, u0: np.ndarray,
               v0: np.ndarray) -> np.ndarray:
        """The new camera's depth per pixel [H * W] where the previous surface lands (inf
        elsewhere)."""
        # 1. splat the previous surface points into the new camera (nearest wins)
        h, w = cam.height, cam.width
        o, d = prev.rays if prev.rays is not None else rays_for_pixels(prev.cam, u0.ravel(),
                                                                         v0.ravel())
        points = o + prev_surface.reshape(-1, 1).astype(np.float64) * d
        u, v, z = _project(cam, points)
        ok = (z > 0) & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ok &= prev.opacity.ravel() > self.settings.empty   # background has no surface to splat
        target = np.floor(v[ok]).astype(np.int64) * w + np.floor(u[ok]).astype(np.int64)
        zbuf = np.full(h * w, np.inf)
        np.minimum.at(zbuf, target, z[ok])
        return _fill_cracks(zbuf.reshape(h, w)).ravel()

    def _reused_pixels(self, prev: _Frame, prev_surface: np.ndarray, cam: Camera, on: np.ndarray,
                       dn: np.ndarray, z_new: np.ndarray):
        """((rgb, depth, opacity, eye, age) [H * W, ...], filled at the trusted pixels from the
        previous frame; trusted bool [H * W])."""
        # 2. lift each new pixel centre to that depth, gather from the previous frame
        h, w = cam.height, cam.width
        n = h * w
        landed = np.isfinite(z_new)
        lifted = on + np.where(landed, z_new, 0.0)[:, None] * dn      # camera z of dn is -1
        pu, pv, pz = _project(prev.cam, lifted)
        eps = 1e-6  # border pixel centres map onto themselves up to rounding
        inside = landed & (pz > 0) & (pu >= 0.5 - eps) & (pu <= w - 0.5 + eps) & \
            (pv >= 0.5 - eps) & (pv <= h - 0.5 + eps)
        trusted = inside.copy()
        idx = np.flatnonzero(inside)
        rgb = np.empty((n, 3), np.float32)
        depth = np.empty(n, np.float32)
        opacity = np.empty(n, np.float32)
        eye = np.empty((n, 3))
        age = np.zeros(n, np.int32)
        if idx.size:
            value, corner_depth, corner_opacity, corner_age = _gather(prev, prev_surface,
                                                                      pu[idx], pv[idx])
            parallax = _parallax(prev.cam, on[idx], dn[idx], z_new[idx], pu[idx], pv[idx])
            failed = self._failures(parallax, value, pz[idx], corner_depth, corner_opacity,
                                    corner_age, lifted[idx], cam.c2w[:3, 3])
            self.last_reasons = {"not_landed": int(n - landed.sum()),
                                 "outside": int(landed.sum() - idx.size),
                                 **{k: int(v.sum()) for k, v in failed.items()}}
            trusted[idx] = ~np.any(list(failed.values()), axis=0)
            # the model's depth of the new ray: the surface where it was lifted, plus the
            # background's share at the far bound (as the model composites it)
            new_depth = z_new[idx] if self.far is None else \
                value[:, 4] * z_new[idx] + (1.0 - value[:, 4]) * self.far
            rgb[idx], depth[idx], opacity[idx] = value[:, :3], new_depth, value[:, 4]
            eye[idx], age[idx] = value[:, 5:8], corner_age + 1
        return (rgb, depth, opacity, eye, age), trusted

    def _failures(self, parallax: np.ndarray, value: np.ndarray, pz: np.ndarray,
                  corner_depth: np.ndarray, corner_opacity: np.ndarray, corner_age: np.ndarray,
                  x: np.ndarray, eye_now: np.ndarray) -> dict[str, np.ndarray]:
        """Per trust test (depth_edge, off_surface, silhouette, view_turned, too_old), bool [M]:
        the gathered pixels that fail it."""
        s = self.settings
        spread = corner_depth.max(1) / np.maximum(corner_depth.min(1), 1e-9) - 1.0
        mismatch = np.abs(value[:, 3] - pz) / np.maximum(pz, 1e-9)
        agree = parallax * mismatch <= s.pixel_tolerance
        solid = (corner_opacity.min(1) >= s.opaque) & \
            (corner_opacity.max(1) - corner_opacity.min(1) <= s.opacity_tolerance)
        # view direction from which each colour was evaluated vs now
        a, b = x - value[:, 5:8], x - eye_now
        cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1),
                                          1e-12)
        turned = cos < np.cos(np.deg2rad(s.max_angle_deg))
        young = corner_age + 1 <= s.max_age
        flat = parallax * spread <= s.pixel_tolerance
        return {"depth_edge": ~flat, "off_surface": ~agree, "silhouette": ~solid,
                "view_turned": turned, "too_old": ~young}


def _fill_cracks(grid: np.ndarray) -> np.ndarray:
    """The splatted depths [H, W] with each empty (inf) pixel given its nearest neighbour's."""
    # One-pixel cracks between splats: the trust tests still reject any filled pixel that lands
    # on another surface.
    h, w = grid.shape
    padded = np.pad(grid, 1, constant_values=np.inf)
    near = np.min([padded[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
                   for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    return np.where(np.isfinite(grid), grid, near)


def _gather(prev: _Frame, prev_surface: np.ndarray, pu: np.ndarray, pv: np.ndarray):
    """(the previous frame's rgb, surface depth, opacity and eye [M, 8] sampled bilinearly at
    pu, pv; its four corners' depths and opacities [M, 4]; the nearest pixel's age [M])."""
    h, w = prev_surface.shape
    stacked = np.concatenate([prev.rgb, prev_surface[..., None], prev.opacity[..., None],
                              prev.eye], axis=-1).astype(np.float64)
    value, corners = _bilinear(stacked, pu, pv)
    corner_depth = np.stack([prev_surface[r, c] for r, c in corners], 1)
    corner_opacity = np.stack([prev.opacity[r, c] for r, c in corners], 1)
    # the age of the nearest previous pixel (the max of four staggered ages would expire almost
    # every pixel early)
    near_r = np.clip(np.rint(pv - 0.5).astype(np.int64), 0, h - 1)
    near_c = np.clip(np.rint(pu - 0.5).astype(np.int64), 0, w - 1)
    return value, corner_depth, corner_opacity, prev.age[near_r, near_c]


def _parallax(prev_cam: Camera, on: np.ndarray, dn: np.ndarray, z: np.ndarray, pu: np.ndarray,
              pv: np.ndarray) -> np.ndarray:
    """Pixels [M] the previous frame's sample moves per unit of relative depth at each pixel."""
    eps = 1e-3
    qu, qv, _ = _project(prev_cam, on + (z * (1 + eps))[:, None] * dn)
    return np.hypot(qu - pu, qv - pv) / eps
