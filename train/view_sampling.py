"""Online view sampling (OVS): fresh camera poses drawn from the distribution of the TRAINING poses.

Two samplers, one per capture rig, both fitted to training cameras only (held-out poses never
enter the fit, unlike the paper's public release):

- ``ForwardSampler`` (forward-facing): positions uniform in the box spanned by the training camera
  centres along their principal axes, looking at the rig's focus point with the mean up vector.
- ``OrbitSampler`` (360): positions on the sphere shell around the point the cameras look at,
  within the training cameras' radius and elevation range, any azimuth inside the covered arc.

Each sampler draws with its own ``torch.Generator`` so a run is deterministic per seed and each
distributed rank draws its own stream.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from nerdf.runtime.cameras import Camera, look_at, rays_for_pixels


def _up_for(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``up``, or world x where ``up`` is parallel to the view (a sample straight above the
    centre): look_at refuses a parallel up, and any perpendicular serves a sampled view."""
    back = eye - target
    back = back / np.linalg.norm(back)
    if np.linalg.norm(np.cross(up, back)) < 1e-8:
        return np.array([1.0, 0.0, 0.0])
    return up


def focus_point(c2ws: np.ndarray) -> np.ndarray:
    """Least-squares point closest to all camera axes (where a rig's cameras look)."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for c2w in c2ws:
        axis = -c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
        proj = np.eye(3) - np.outer(axis, axis)
        a += proj
        b += proj @ c2w[:3, 3]
    return np.linalg.lstsq(a, b, rcond=None)[0]


class ForwardSampler:
    """Poses for forward-facing rigs (fitted to training cameras)."""

    def __init__(self, cameras: list[Camera], focus_depth: float | None = None) -> None:
        c2ws = np.stack([c.c2w for c in cameras])
        self.template = cameras[0]
        centres = c2ws[:, :3, 3]
        self.mean = centres.mean(0)
        # principal axes of the centres; extent = half range along each (uniform box)
        _, _, vt = np.linalg.svd(centres - self.mean, full_matrices=False)
        self.axes = vt
        coords = (centres - self.mean) @ vt.T
        self.half_range = np.maximum(np.abs(coords).max(0), 1e-6)
        self.up = c2ws[:, :3, 1].mean(0)
        self.up /= np.linalg.norm(self.up)
        axis = -c2ws[:, :3, 2].mean(0)
        axis /= np.linalg.norm(axis)
        if focus_depth is None:
            # Forward rigs have nearly parallel axes, so the least-squares focus point is
            # ill-conditioned; fall back to a fixed depth along the mean axis when it is.
            f = focus_point(c2ws)
            depth = float((f - self.mean) @ axis)
            focus_depth = depth if np.isfinite(depth) and depth > 0 else 1.0
        self.target = self.mean + focus_depth * axis

    def sample(self, generator: torch.Generator) -> np.ndarray:
        u = torch.rand(3, generator=generator, dtype=torch.float64).numpy() * 2.0 - 1.0
        eye = self.mean + (u * self.half_range) @ self.axes
        return look_at(eye, self.target, _up_for(eye, self.target, self.up))


class OrbitSampler:
    """Poses for 360 rigs: spherical shell around the look-at centre (fitted to training cameras)."""

    def __init__(self, cameras: list[Camera]) -> None:
        c2ws = np.stack([c.c2w for c in cameras])
        self.template = cameras[0]
        self.centre = focus_point(c2ws)
        self.up = c2ws[:, :3, 1].mean(0)
        norm = np.linalg.norm(self.up)
        self.up = self.up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])
        offsets = c2ws[:, :3, 3] - self.centre
        radii = np.linalg.norm(offsets, axis=1)
        self.radius = (radii.min(), radii.max())
        elevation = np.arcsin(np.clip(offsets @ self.up / radii, -1, 1))
        self.elevation = (elevation.min(), elevation.max())
        # orthonormal frame (e1, e2, up) for azimuths
        e1 = np.cross(self.up, [1.0, 0.0, 0.0])
        if np.linalg.norm(e1) < 1e-6:
            e1 = np.cross(self.up, [0.0, 1.0, 0.0])
        self.e1 = e1 / np.linalg.norm(e1)
        self.e2 = np.cross(self.up, self.e1)
        azimuth = np.sort(np.arctan2(offsets @ self.e2, offsets @ self.e1))
        # the covered arc: the circle minus its largest gap between neighbouring cameras
        gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 2 * math.pi]))
        widest = int(np.argmax(gaps))
        if gaps[widest] > math.pi / 2:
            self.azimuth = (azimuth[(widest + 1) % len(azimuth)],
                            azimuth[(widest + 1) % len(azimuth)] + 2 * math.pi - gaps[widest])
        else:
            self.azimuth = (-math.pi, math.pi)

    def sample(self, generator: torch.Generator) -> np.ndarray:
        u = torch.rand(3, generator=generator, dtype=torch.float64).numpy()
        radius = self.radius[0] + u[0] * (self.radius[1] - self.radius[0])
        # uniform on the sphere between the two elevations: uniform in sin(elevation)
        lo, hi = np.sin(self.elevation[0]), np.sin(self.elevation[1])
        elev = np.arcsin(lo + u[1] * (hi - lo))
        az = self.azimuth[0] + u[2] * (self.azimuth[1] - self.azimuth[0])
        direction = (np.cos(elev) * (np.cos(az) * self.e1 + np.sin(az) * self.e2)
                     + np.sin(elev) * self.up)
        eye = self.centre + radius * direction
        return look_at(eye, self.centre, _up_for(eye, self.centre, self.up))


def make_sampler(cameras: list[Camera], rig: str):
    """The OVS sampler for a rig: 'forward' (NDC scenes) or 'orbit' (bounded 360 scenes)."""
    if rig == "forward":
        return ForwardSampler(cameras)
    if rig == "orbit":
        return OrbitSampler(cameras)
    raise ValueError(f"unknown rig {rig!r} (expected 'forward' or 'orbit')")


def sample_rays(camera: Camera, c2w: np.ndarray, n_rays: int, generator: torch.Generator
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """n_rays random pixels (uniform over the image, jittered inside pixels) of a camera at c2w.

    Returns:
        rays_o, rays_d: [n_rays, 3] float32 tensors.
    """
    cam = Camera(c2w, camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)
    uv = torch.rand(n_rays, 2, generator=generator, dtype=torch.float64).numpy()
    o, d = rays_for_pixels(cam, uv[:, 0] * cam.width, uv[:, 1] * cam.height)
    return torch.from_numpy(o).float(), torch.from_numpy(d).float()
