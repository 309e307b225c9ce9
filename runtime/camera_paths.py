"""Camera paths for rendering a video of a capture, torch-free (numpy only).

- ``spiral_path``: an LLFF-style spiral around the average pose of forward-facing cameras,
  focused at ``focus_depth_from_bounds`` of the scene's depth bounds;
- ``orbit_path``: a circle around the point 360 cameras look at, at their mean radius and
  elevation;
- ``capture_path``: the one of the two a capture's rig suggests;
- ``average_pose``: the mean pose (the spiral's centre, and NeRF's LLFF recentring).

Every path takes the intrinsics of the first camera it is given; write one with
poses.write_camera_path.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .cameras import Camera, look_at, unit_vector
from .checks import PoseError, positive
from .pose_stats import estimate_up, look_at_centre


def _stack(cameras: Sequence[Camera]) -> np.ndarray:
    if not cameras:
        raise PoseError("path generation needs at least one camera")
    return np.stack([c.c2w for c in cameras])


def average_pose(c2ws: np.ndarray) -> np.ndarray:
    """[4, 4] mean pose of [N, 4, 4] cameras (NeRF's LLFF recentring and the spiral's centre).

    Mean position; z = the normalised mean backward axis; x = (mean up) x z, normalised; y = z x x.
    When the mean up is parallel to z (a full ring of cameras tilted about one axis, where both
    means point along it) x is cameras[0]'s right axis made orthogonal to z, so the result stays
    a rotation instead of amplifying rounding noise. Raises PoseError when the mean backward
    axis is zero (no common view direction).
    """
    c2ws = np.asarray(c2ws, np.float64)
    z = unit_vector(c2ws[:, :3, 2].mean(0), "average_pose: mean view axis")
    x = np.cross(c2ws[:, :3, 1].mean(0), z)
    if not np.linalg.norm(x) > 1e-6:
        right = c2ws[0, :3, 0]
        x = right - (right @ z) * z
    x = unit_vector(x, "average_pose: mean up x mean view axis")
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, y, z, c2ws[:, :3, 3].mean(0)
    return out


def _like(ref: Camera, c2w: np.ndarray, name: str) -> Camera:
    return Camera(c2w, ref.fx, ref.fy, ref.cx, ref.cy, ref.width, ref.height, name)


def _frames(n_frames: int) -> int:
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise PoseError(f"n_frames must be a positive integer, got {n_frames!r}")
    return int(n_frames)


def _capture_frame(offsets: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """[3, 3] columns: principal axes of position offsets [N, 3], matched to the columns of ``rot``.

    Each column of ``rot`` (the average camera's x, y, z) takes the principal axis it is most
    aligned with (the best of the 6 permutations), with the sign made to agree, so the spiral runs
    in the plane the cameras actually span instead of the average image plane (which a tilted rig
    leaves, stepping outside the training poses).
    """
    cov = offsets.T @ offsets / max(len(offsets), 1)
    _, vecs = np.linalg.eigh(cov)
    best, best_score = None, -1.0
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        cand = vecs[:, perm]
        score = float(np.sum(np.abs(np.sum(cand * rot, axis=0))))
        if score > best_score + 1e-12:
            best, best_score = cand, score
    signs = np.sign(np.sum(best * rot, axis=0))
    signs[signs == 0] = 1.0
    return best * signs


def spiral_path(cameras: Sequence[Camera], n_frames: int = 60, *, focus_depth: float,
                n_rotations: float = 2.0, z_rate: float = 0.5, radius_scale: float = 1.0,
                percentile: float = 90.0) -> list[Camera]:
    """An LLFF-style spiral around the average pose of forward-facing cameras.

    Positions: the mean camera position plus (cos a, -sin a, -sin(z_rate a)) times per-axis radii
    along the capture's principal axes (matched to the average camera's right, up and back axes;
    see _capture_frame); the radii are the ``percentile`` of |position offsets| along each axis,
    times ``radius_scale``. Every frame looks at the point ``focus_depth`` in front of the average
    pose, with the average up. Intrinsics are those of ``cameras[0]``.

    Args:
        cameras: the training cameras (forward-facing).
        n_frames: number of cameras returned.
        focus_depth: distance (world units, > 0) along the mean view axis to the look-at point,
            e.g. focus_depth_from_bounds(near, far).
    Returns:
        n_frames Cameras.
    """
    n = _frames(n_frames)
    focus_depth = positive(focus_depth, "spiral_path", "focus_depth")
    c2ws = _stack(cameras)
    avg = average_pose(c2ws)
    rot, centre = avg[:3, :3], avg[:3, 3]
    offsets = c2ws[:, :3, 3] - centre
    frame = _capture_frame(offsets, rot)
    radii = np.percentile(np.abs(offsets @ frame), percentile, axis=0) * radius_scale
    focus = centre - focus_depth * rot[:, 2]           # the camera looks down its -z axis
    out = []
    for k, a in enumerate(np.linspace(0.0, 2.0 * np.pi * n_rotations, n, endpoint=False)):
        local = np.array([np.cos(a), -np.sin(a), -np.sin(z_rate * a)]) * radii
        eye = centre + frame @ local
        out.append(_like(cameras[0], look_at(eye, focus, rot[:, 1]), f"spiral_{k:04d}"))
    return out


def focus_depth_from_bounds(near: float, far: float, weight: float = 0.75) -> float:
    """A spiral focus depth between the scene bounds, weighted in disparity (1/depth) as LLFF does."""
    near = positive(near, "focus_depth_from_bounds", "near")
    far = positive(far, "focus_depth_from_bounds", "far")
    return 1.0 / ((1.0 - weight) / near + weight / far)


def capture_path(cameras: Sequence[Camera], kind: str, near: float, far: float,
                 n_frames: int = 60) -> tuple[str, list[Camera]]:
    """The camera path a capture's training cameras suggest: ("spiral", an LLFF-style spiral
    focused where the depth bounds put the scene) for a forward-facing ("ndc") scene, else
    ("orbit", orbit_path)."""
    if kind == "ndc":
        focus = focus_depth_from_bounds(near, far)
        return "spiral", spiral_path(cameras, n_frames=n_frames, focus_depth=focus)
    return "orbit", orbit_path(cameras, n_frames=n_frames)


def orbit_path(cameras: Sequence[Camera], n_frames: int = 60) -> list[Camera]:
    """A circle around the point the cameras look at, at their mean radius and elevation.

    The centre is the least-squares point nearest all optical axes; "up" is
    pose_stats.estimate_up; the circle starts at cameras[0]'s azimuth and turns counter-clockwise about up.
    Intrinsics are those of ``cameras[0]``.

    Returns:
        n_frames Cameras. Raises PoseError when the axes are (nearly) parallel (no centre).
    """
    n = _frames(n_frames)
    c2ws = _stack(cameras)
    try:
        centre = look_at_centre(c2ws)
    except ValueError as err:
        raise PoseError(f"orbit_path: {err}") from None
    try:
        up = estimate_up(c2ws)
    except ValueError as err:
        raise PoseError(f"orbit_path: {err}") from None
    rel = c2ws[:, :3, 3] - centre
    radius = np.linalg.norm(rel, axis=1)
    if not np.all(radius > 1e-9):
        raise PoseError("orbit_path: a camera sits on the look-at centre")
    elevation = float(np.mean(np.arcsin(np.clip(rel @ up / radius, -1.0, 1.0))))
    r = float(radius.mean())
    start = rel[0] - (rel[0] @ up) * up
    if np.linalg.norm(start) < 1e-9 * r:
        start = np.eye(3)[int(np.argmin(np.abs(up)))]
        start = start - (start @ up) * up
    e1 = unit_vector(start, "orbit_path: start azimuth")
    e2 = np.cross(up, e1)
    out = []
    for k, phi in enumerate(np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)):
        direction = np.cos(elevation) * (np.cos(phi) * e1 + np.sin(phi) * e2) + np.sin(elevation) * up
        out.append(_like(cameras[0], look_at(centre + r * direction, centre, up), f"orbit_{k:04d}"))
    return out
