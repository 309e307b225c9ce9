"""The one validator module, torch-free (in the style of kornia's ``core/check.py``): numbers,
whole numbers, image sides, angles, 4x4 poses and the camera they build.

Every check takes the location (file, frame; may be empty) and the field, and raises an error
whose message names both, e.g. ``camera_path.json: frame 3: camera_to_world must have 16 numbers
..., got 15``. The error type is PoseError unless ``error=`` gives the caller's own (the dataset
loader's DatasetError, the contract's ContractError), so each stage keeps its exception type and
all of them word the same failure the same way.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .cameras import Camera, CameraError

# Limits on what a pose file may ask for; beyond them a request is a mistake or an attack on the
# renderer's memory, not a real camera.
MAX_SIDE = 16384                   # pixels per image side
MAX_PIXELS = 64 * 1024 * 1024      # pixels per frame (8192 x 8192)
MAX_TRANSLATION = 1e9              # |camera position| in world units: keeps float32 rays finite
MAX_RAY_SLOPE = 1e4                # |x/z| of a corner ray: a field of view of ~179.99 degrees
ORTHO_TOL = 1e-3                   # same tolerance as Camera's own check
BOTTOM_ROW_TOL = 1e-6


class PoseError(ValueError):
    """A pose file or camera description is invalid; the message names file, frame and field."""


def fail(loc: str, msg: str, error: type[ValueError] = PoseError) -> ValueError:
    """``error("loc: msg")`` (just msg without a location), to raise."""
    return error(f"{loc}: {msg}" if loc else msg)


def json_kind(value: Any) -> str:
    """The JSON name of a value's type, for error messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, (int, float)):
        return "a number"
    return type(value).__name__


def number(value: Any, loc: str, field: str, error: type[ValueError] = PoseError) -> float:
    """A finite real number (JSON number; booleans and strings are refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise fail(loc, f"{field} must be a number, got {json_kind(value)}", error)
    try:
        x = float(value)
    except OverflowError:
        raise fail(loc, f"{field} is too large to be a float", error) from None
    if not math.isfinite(x):
        raise fail(loc, f"{field} must be finite, got {x}", error)
    return x


def whole(value: Any, loc: str, field: str, minimum: int = 1,
          error: type[ValueError] = PoseError) -> int:
    """An integer >= ``minimum`` (integral floats such as 4.0 pass; booleans do not)."""
    ok = (isinstance(value, (int, np.integer, float)) and not isinstance(value, bool)
          and math.isfinite(value) and int(value) == value and value >= minimum)
    if not ok:
        raise fail(loc, f"{field} must be an integer >= {minimum}, got {value!r:.40}", error)
    return int(value)


def positive(value: Any, loc: str, field: str) -> float:
    x = number(value, loc, field)
    if x <= 0:
        raise fail(loc, f"{field} must be positive, got {x}")
    return x


def side(value: Any, loc: str, field: str) -> int:
    """An image side in pixels: a positive integer (integral floats such as 504.0 pass)."""
    x = number(value, loc, field)
    if x != math.floor(x):
        raise fail(loc, f"{field} must be an integer, got {x}")
    if x <= 0:
        raise fail(loc, f"{field} must be positive, got {int(x)}")
    if x > MAX_SIDE:
        raise fail(loc, f"{field} {int(x)} exceeds the limit of {MAX_SIDE} pixels")
    return int(x)


def check_area(width: int, height: int, loc: str) -> None:
    if width * height > MAX_PIXELS:
        raise fail(loc, f"{width}x{height} is {width * height} pixels per frame, more than the "
                         f"limit of {MAX_PIXELS}")


def angle(value: Any, loc: str, field: str, full: float, unit: str) -> float:
    """A field-of-view angle strictly inside (0, full)."""
    x = number(value, loc, field)
    if not 0.0 < x < full:
        raise fail(loc, f"{field} must be in (0, {full:g}) {unit}, got {x}")
    return x


def focal_from_fov(fov_rad: float, size: int) -> float:
    return 0.5 * size / math.tan(0.5 * fov_rad)


def matrix(value: Any, loc: str, field: str) -> np.ndarray:
    """A 4x4 or 3x4 matrix given as nested rows or as 16 / 12 numbers, row-major -> [4, 4]."""
    if not isinstance(value, (list, tuple)):
        raise fail(loc, f"{field} must be a list (4x4 or 3x4 rows, or 16/12 numbers row-major), "
                         f"got {json_kind(value)}")
    if value and all(isinstance(row, (list, tuple)) for row in value):
        if len(value) not in (3, 4):
            raise fail(loc, f"{field} must have 4 or 3 rows, got {len(value)}")
        numbers = []
        for r, row in enumerate(value):
            if len(row) != 4:
                raise fail(loc, f"{field} row {r} must have 4 numbers, got {len(row)}")
            numbers += [number(x, loc, f"{field}[{r}][{c}]") for c, x in enumerate(row)]
    else:
        if len(value) not in (16, 12):
            raise fail(loc, f"{field} must have 16 numbers (or 12, or 4x4/3x4 nested rows), "
                             f"got {len(value)}")
        numbers = [number(x, loc, f"{field}[{k}]") for k, x in enumerate(value)]
    m = np.asarray(numbers, dtype=np.float64).reshape(-1, 4)
    if m.shape[0] == 3:
        return np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > BOTTOM_ROW_TOL:
        raise fail(loc, f"{field} bottom row must be [0, 0, 0, 1], got {m[3].tolist()}")
    m[3] = [0.0, 0.0, 0.0, 1.0]
    return m


def check_pose(m: np.ndarray, loc: str, field: str) -> np.ndarray:
    """Reject camera-to-world matrices whose rotation is not a rotation, or absurd positions."""
    rot = m[:3, :3]
    if np.max(np.abs(rot)) > 1.5:  # no rotation has such entries (and R^T R could overflow)
        raise fail(loc, f"{field} rotation is not orthonormal with det +1 "
                         f"(entry of magnitude {np.max(np.abs(rot)):.3g})")
    err = float(np.max(np.abs(rot.T @ rot - np.eye(3))))
    det = float(np.linalg.det(rot))
    if err > ORTHO_TOL or det <= 0:
        raise fail(loc, f"{field} rotation is not orthonormal with det +1 "
                         f"(max |R^T R - I| = {err:.3g}, det = {det:.4g})")
    if np.max(np.abs(m[:3, 3])) > MAX_TRANSLATION:
        raise fail(loc, f"{field} translation exceeds {MAX_TRANSLATION:g} in magnitude")
    return m


def pose(value: Any, loc: str, field: str) -> np.ndarray:
    return check_pose(matrix(value, loc, field), loc, field)


def check_ray_slope(fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                     loc: str) -> None:
    """Corner rays must stay finite in float32: bounds the field of view and the principal point."""
    slope = max(max(abs(cx), abs(width - cx)) / fx, max(abs(cy), abs(height - cy)) / fy)
    if slope > MAX_RAY_SLOPE:
        raise fail(loc, f"fx/fy/cx/cy give a field of view too wide to render (corner ray slope "
                         f"{slope:.3g} > {MAX_RAY_SLOPE:g})")


def make_camera(c2w: np.ndarray, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
            name: str, loc: str) -> Camera:
    """Build a Camera, turning its own CameraError into a PoseError that names file and frame."""
    check_area(width, height, loc)
    check_ray_slope(fx, fy, cx, cy, width, height, loc)
    try:
        return Camera(c2w, fx, fy, cx, cy, width, height, name)
    except CameraError as err:
        raise fail(loc, str(err)) from None
