"""The built-in scene's camera rigs: where its views are taken from.

``forward_rig`` (LLFF-like, forward-facing) and ``orbit_rig`` (Blender-like, 360) return
``nerdf.runtime.cameras.Camera`` lists (OpenGL axes, c2w) in the generation frame (+z up) of the
analytic field (``scene_field``); ``RIG_BOUNDS`` gives each rig's ray-parameter range [near, far]
(t = camera z-depth, since ray directions are not normalised). numpy only.

``SceneError`` (a bad built-in scene request) lives here, in the lowest of the three built-in
scene modules, so that the field and the writers (``scenes``) raise the same error.
"""

from __future__ import annotations

import math

import numpy as np

from nerdf.runtime.cameras import Camera, look_at

RIGS = ("forward", "orbit")
# Ray-parameter range of each rig (t = camera z-depth): the forward rig sees the floor at depth
# ~4.2 and the rod's top at ~2.7; the orbit rig (radius 4) sees a field bounded by radius 1.5.
RIG_BOUNDS = {"forward": (2.0, 5.0), "orbit": (2.5, 5.5)}
FOV_X_DEG = 60.0
ORBIT_RADIUS = 4.0
# Largest side of a generated view: each view is rendered by quadrature in memory, and past this
# size a single frame needs tens of GB (100000x100000 was a MemoryError, an internal error).
MAX_VIEW_SIDE = 4096


class SceneError(ValueError):
    """A built-in scene request is invalid; the message names the argument at fault."""


def _camera(c2w: np.ndarray, width: int, height: int, name: str) -> Camera:
    focal = 0.5 * width / math.tan(0.5 * math.radians(FOV_X_DEG))
    return Camera(c2w, focal, focal, width / 2.0, height / 2.0, width, height, name)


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
