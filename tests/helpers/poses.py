"""Camera-to-world matrices for tests: rotations (about an axis, or from a quaternion), a pose
from a rotation and a centre, and forward-facing and orbit rigs (their look-at poses come from
runtime.cameras.look_at).

Poses are OpenGL c2w [4, 4] (camera looks down its -z axis, y up), as the loaders return them.
"""

from __future__ import annotations

import numpy as np

from nerdf.runtime.cameras import look_at


def rotation(axis, angle: float) -> np.ndarray:
    """Rodrigues rotation matrix [3, 3] about ``axis`` (any length) by ``angle`` radians."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def quaternion_rotation(q) -> np.ndarray:
    """Rotation matrix [3, 3] of a non-zero quaternion (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose(rot: np.ndarray, centre) -> np.ndarray:
    """The c2w [4, 4] with rotation ``rot`` and camera centre ``centre``."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, centre
    return out


def forward_facing_poses(n: int, rng) -> np.ndarray:
    """[n, 4, 4] OpenGL c2w, all within ~10 degrees of a tilted common axis."""
    base = rotation([1.0, 2.0, 0.5], 0.7)
    out = []
    for _ in range(n):
        small = rotation(rng.normal(size=3), rng.uniform(0, np.deg2rad(10)))
        offset = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.2, 0.2)])
        out.append(pose(base @ small, base @ offset + np.array([3.0, -2.0, 5.0])))
    return np.stack(out)


def orbit_poses(n: int, radius: float = 4.0) -> np.ndarray:
    """[n, 4, 4] cameras evenly on a circle of ``radius`` at z = 1, looking at the origin."""
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([look_at([radius * np.cos(a), radius * np.sin(a), 1.0], np.zeros(3),
                             np.array([0.0, 0.0, 1.0]))
                     for a in angles])
