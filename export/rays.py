"""What an exported graph takes, and the rays an export is traced and checked on.

- ``upsample_factor`` / ``graph_inputs``: a frame model (a student with an upsampler) takes an
  f-times smaller ray map [h, w, 3] and renders a frame; any other module takes rays [N, 3];
- ``scene_camera``: the scene's default camera (or a stand-in);
- ``training_like_cameras`` / ``parity_rays``: cameras spread like the training poses, and random
  rays near them, which parity (export/parity.py) compares ONNX and PyTorch on.
"""

from __future__ import annotations

import numpy as np
from torch import nn

from nerdf.runtime.cameras import Camera, camera_rays, look_at, rays_for_pixels
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.upsampling import frame_rays

PARITY_RAYS = 4096       # random rays the parity check compares ONNX and PyTorch on
# Frustum margin and origin jitter for the random parity rays: a little outside what the default
# camera sees, so rays near the image border (and slightly beyond) are covered too.
FRUSTUM_MARGIN = 0.1
ORIGIN_JITTER = 0.05


def upsample_factor(module: nn.Module) -> int:
    """f of a student that renders frames from an f-times smaller ray map (1: one ray a pixel)."""
    return int(getattr(module, "upsampler", None).factor) if getattr(module, "upsampler", None) \
        is not None else 1


def graph_inputs(module: nn.Module, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """What the module's graph takes for a camera: rays [H*W, 3], or for a frame model its
    low-resolution rays [h, w, 3] (runtime.upsampling)."""
    factor = upsample_factor(module)
    return frame_rays(cam, factor) if factor > 1 else camera_rays(cam)


def scene_camera(scene: SceneInfo) -> Camera:
    """The scene's default camera, or a plausible stand-in when the scene has none.

    Stand-ins: NDC scenes look down -z from the origin with the NDC training intrinsics; bounded
    scenes look at the origin from +z at the middle of [near, far].
    """
    cam = scene.default_camera
    if cam:
        c2w = cam.get("camera_to_world", np.eye(4).tolist())
        if all(k in cam for k in ("fx", "fy", "cx", "cy", "width", "height")):
            return Camera(c2w, cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"])
        from nerdf.runtime.poses import parse_camera_dict  # fov_y and other schema forms
        return parse_camera_dict({"camera_to_world": c2w, **cam})
    if scene.kind == "ndc":
        w, h, f = int(scene.ndc["width"]), int(scene.ndc["height"]), float(scene.ndc["focal"])
        return Camera(np.eye(4), f, f, w / 2, h / 2, w, h)
    c2w = np.eye(4)
    c2w[2, 3] = 0.5 * (scene.near + scene.far)
    return Camera.from_fov(c2w, 50.0, 128, 96)


def training_like_cameras(scene: SceneInfo, n: int = 8, seed: int = 0) -> list[Camera]:
    """Cameras spread like the training poses (scene.pose_distribution), default intrinsics.

    Orbit rigs: random azimuths (and elevations within the training spread) at the mean radius,
    looking at the centre. Forward rigs: the default camera's rotation at positions drawn from
    the training positions' principal axes and spread. Without usable statistics: the default
    camera alone.
    """
    base = scene_camera(scene)
    dist = scene.pose_distribution or {}
    rng = np.random.default_rng(seed)
    cams = [base]
    try:
        if dist.get("rig") == "orbit":
            centre, up = np.asarray(dist["center"], float), np.asarray(dist["up"], float)
            ref = np.asarray(dist["azimuth_ref"], float)
            side = np.cross(up, ref)
            radius = float(dist["radius_mean"])
            for _ in range(n - 1):
                az = rng.uniform(0, 2 * np.pi)
                el = np.deg2rad(float(dist["elevation_mean_deg"])
                                + rng.uniform(-1, 1) * float(dist["elevation_edge_deg"]))
                eye = centre + radius * (np.cos(el) * (np.cos(az) * ref + np.sin(az) * side)
                                         + np.sin(el) * up)
                c2w = look_at(eye, centre, up)
                cams.append(Camera(c2w, base.fx, base.fy, base.cx, base.cy, base.width, base.height))
        elif dist.get("rig") == "forward":
            mu = np.asarray(dist["position_mean"], float)
            axes = np.asarray(dist["position_axes"], float)
            std = np.asarray(dist["position_std"], float)
            for _ in range(n - 1):
                c2w = base.c2w.copy()
                c2w[:3, 3] = mu + axes.T @ (std * rng.normal(size=3))
                cams.append(Camera(c2w, base.fx, base.fy, base.cx, base.cy, base.width, base.height))
    except (KeyError, TypeError, ValueError):  # statistics of another version: default only
        cams = [base]
    return cams


def parity_rays(scene: SceneInfo, n: int = PARITY_RAYS, seed: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Random rays near the training cameras: [n, 3] origins and directions, float32.

    Each ray takes one of training_like_cameras(scene) and a pixel uniform over its image widened
    by FRUSTUM_MARGIN on each side; its origin is jittered by ORIGIN_JITTER x a scene scale (NDC:
    the near plane distance; bounded: the camera's distance to the origin, else far).
    """
    rng = np.random.default_rng(seed)
    cams = training_like_cameras(scene, seed=seed)
    base = cams[0]
    if scene.kind == "ndc":
        scale = float(scene.ndc["near"])
    else:
        scale = float(np.linalg.norm(base.c2w[:3, 3])) or scene.far
    which = rng.integers(0, len(cams), n)
    u = rng.uniform(-FRUSTUM_MARGIN, 1 + FRUSTUM_MARGIN, n) * base.width
    v = rng.uniform(-FRUSTUM_MARGIN, 1 + FRUSTUM_MARGIN, n) * base.height
    o = np.empty((n, 3))
    d = np.empty((n, 3))
    for k, cam in enumerate(cams):
        sel = which == k
        o[sel], d[sel] = rays_for_pixels(cam, u[sel], v[sel])
    o = o + rng.normal(0.0, ORIGIN_JITTER * scale, o.shape)
    return o.astype(np.float32), d.astype(np.float32)
