"""Camera pose files -> Camera objects, torch-free (numpy + json only).

Formats, told apart by content (not by file name):

- ours (docs/camera_json.md): one camera ``{"camera_to_world", "fx"/"fy"/"cx"/"cy" or "fov_y",
  "width", "height"}``, or a path ``{"cameras": [camera, ...]}``;
- Blender ``transforms*.json``: ``camera_angle_x`` (horizontal fov, radians) and
  ``frames[].transform_matrix``;
- nerfstudio / instant-ngp ``transforms.json``: pixel intrinsics ``fl_x, fl_y, cx, cy, w, h`` at the
  top level or per frame, ``frames[].transform_matrix``;
- nerfstudio ``camera_path.json``: ``render_width, render_height, camera_path[].camera_to_world``
  (16 numbers row-major) and ``fov`` (vertical, degrees);
- LLFF ``poses_bounds.npy``: an (N, 17) array, each row a 3x5 [down, right, back, translation,
  hwf] matrix followed by the near/far bounds.

Pose frames. A model is trained in the frame its dataset loader moved the capture into (LLFF
recentring and rescaling, nerfstudio rescaling; ``x_model = world_from_file @ x_file``) and
carries that similarity as ``scene.world_from_file``. Files in the capture's own formats
(CAPTURE_FORMATS) hold poses in the capture's frame; our camera JSON holds poses in the model's
frame, as does a camera_path.json that write_camera_path marked ``"nerdf_frame": "model"``.
``load_pose_file(..., frame="auto")`` picks the frame from that (see resolve_pose_frame) and
says which it used; ``load_poses`` applies a world_from_file only when it is given one.

This module is also the one reader of the capture formats' pose conventions for training
(train/datasets.py uses PINHOLE_MODELS, llff_to_opengl and average_pose from here).

Every pose is checked (shape, finite numbers, orthonormal rotation, bottom row 0 0 0 1) and every
failure raises PoseError whose message names the file, the frame and the field, e.g.
``camera_path.json: frame 3: camera_to_world must have 16 numbers ..., got 15``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

from dataclasses import dataclass

import numpy as np

from .cameras import Camera, CameraError
from .pose_stats import estimate_up, look_at_centre

# Limits on what a pose file may ask for; beyond them a request is a mistake or an attack on the
# renderer's memory, not a real camera.
MAX_SIDE = 16384                   # pixels per image side
MAX_PIXELS = 64 * 1024 * 1024      # pixels per frame (8192 x 8192)
MAX_TRANSLATION = 1e9              # |camera position| in world units: keeps float32 rays finite
MAX_RAY_SLOPE = 1e4                # |x/z| of a corner ray: a field of view of ~179.99 degrees
ORTHO_TOL = 1e-3                   # same tolerance as Camera's own check
BOTTOM_ROW_TOL = 1e-6
BLENDER_DEFAULT_SIZE = 800         # NeRF-synthetic renders when a Blender file gives no w/h

OUR_CAMERA_KEYS = frozenset(
    {"camera_to_world", "fx", "fy", "cx", "cy", "fov_y", "width", "height", "name"})
OUR_PATH_KEYS = frozenset({"cameras", "fps"})
FORMATS = ("nerdf camera json", "nerdf camera list", "blender transforms", "nerfstudio transforms",
           "nerfstudio camera_path", "llff poses_bounds.npy")
# Lens models whose pinhole part we can use (distortion of the capture camera does not matter for
# rendering a new, ideal pinhole view); anything else is not a pinhole camera at all.
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "SIMPLE_RADIAL", "RADIAL")
# Formats whose poses are in the capture's frame (where load_pose_file's "auto" applies the model's
# world_from_file); our camera JSON is in the model's frame.
CAPTURE_FORMATS = ("blender transforms", "nerfstudio transforms", "nerfstudio camera_path",
                   "llff poses_bounds.npy")
POSE_FRAMES = ("auto", "model", "capture")
FRAME_KEY = "nerdf_frame"          # camera_path.json: which frame write_camera_path wrote
_NPY_MAGIC = b"\x93NUMPY"
_MISSING = object()


class PoseError(ValueError):
    """A pose file or camera description is invalid; the message names file, frame and field."""


def is_pinhole_model(model: Any) -> bool:
    """Whether a ``camera_model`` value (COLMAP / nerfstudio name, any case) is a pinhole camera."""
    return isinstance(model, str) and model.upper() in PINHOLE_MODELS


def llff_to_opengl(poses: np.ndarray) -> np.ndarray:
    """LLFF [N, 3, 5] rows [down, right, back, translation, hwf] -> [N, 4, 4] OpenGL c2w
    ([right, up, back] axes), in the file's frame. No checks: callers validate."""
    poses = np.asarray(poses, np.float64)
    c2w = np.tile(np.eye(4), (len(poses), 1, 1))
    c2w[:, :3, 0] = poses[:, :, 1]
    c2w[:, :3, 1] = -poses[:, :, 0]
    c2w[:, :3, 2] = poses[:, :, 2]
    c2w[:, :3, 3] = poses[:, :, 3]
    return c2w


# --------------------------------------------------------------------------- small validators


def _fail(loc: str, msg: str) -> PoseError:
    return PoseError(f"{loc}: {msg}" if loc else msg)


def _json_kind(value: Any) -> str:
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


def _number(value: Any, loc: str, field: str) -> float:
    """A finite real number (JSON number; booleans and strings are refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise _fail(loc, f"{field} must be a number, got {_json_kind(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise _fail(loc, f"{field} is too large to be a float") from None
    if not math.isfinite(x):
        raise _fail(loc, f"{field} must be finite, got {x}")
    return x


def _positive(value: Any, loc: str, field: str) -> float:
    x = _number(value, loc, field)
    if x <= 0:
        raise _fail(loc, f"{field} must be positive, got {x}")
    return x


def _size(value: Any, loc: str, field: str) -> int:
    """An image side in pixels: a positive integer (integral floats such as 504.0 pass)."""
    x = _number(value, loc, field)
    if x != math.floor(x):
        raise _fail(loc, f"{field} must be an integer, got {x}")
    if x <= 0:
        raise _fail(loc, f"{field} must be positive, got {int(x)}")
    if x > MAX_SIDE:
        raise _fail(loc, f"{field} {int(x)} exceeds the limit of {MAX_SIDE} pixels")
    return int(x)


def _check_area(width: int, height: int, loc: str) -> None:
    if width * height > MAX_PIXELS:
        raise _fail(loc, f"{width}x{height} is {width * height} pixels per frame, more than the "
                         f"limit of {MAX_PIXELS}")


def _angle(value: Any, loc: str, field: str, full: float, unit: str) -> float:
    """A field-of-view angle strictly inside (0, full)."""
    x = _number(value, loc, field)
    if not 0.0 < x < full:
        raise _fail(loc, f"{field} must be in (0, {full:g}) {unit}, got {x}")
    return x


def _focal_from_fov(fov_rad: float, size: int) -> float:
    return 0.5 * size / math.tan(0.5 * fov_rad)


def _matrix(value: Any, loc: str, field: str) -> np.ndarray:
    """A 4x4 or 3x4 matrix given as nested rows or as 16 / 12 numbers, row-major -> [4, 4]."""
    if not isinstance(value, (list, tuple)):
        raise _fail(loc, f"{field} must be a list (4x4 or 3x4 rows, or 16/12 numbers row-major), "
                         f"got {_json_kind(value)}")
    if value and all(isinstance(row, (list, tuple)) for row in value):
        if len(value) not in (3, 4):
            raise _fail(loc, f"{field} must have 4 or 3 rows, got {len(value)}")
        numbers = []
        for r, row in enumerate(value):
            if len(row) != 4:
                raise _fail(loc, f"{field} row {r} must have 4 numbers, got {len(row)}")
            numbers += [_number(x, loc, f"{field}[{r}][{c}]") for c, x in enumerate(row)]
    else:
        if len(value) not in (16, 12):
            raise _fail(loc, f"{field} must have 16 numbers (or 12, or 4x4/3x4 nested rows), "
                             f"got {len(value)}")
        numbers = [_number(x, loc, f"{field}[{k}]") for k, x in enumerate(value)]
    m = np.asarray(numbers, dtype=np.float64).reshape(-1, 4)
    if m.shape[0] == 3:
        return np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > BOTTOM_ROW_TOL:
        raise _fail(loc, f"{field} bottom row must be [0, 0, 0, 1], got {m[3].tolist()}")
    m[3] = [0.0, 0.0, 0.0, 1.0]
    return m


def _check_pose(m: np.ndarray, loc: str, field: str) -> np.ndarray:
    """Reject camera-to-world matrices whose rotation is not a rotation, or absurd positions."""
    rot = m[:3, :3]
    if np.max(np.abs(rot)) > 1.5:  # no rotation has such entries (and R^T R could overflow)
        raise _fail(loc, f"{field} rotation is not orthonormal with det +1 "
                         f"(entry of magnitude {np.max(np.abs(rot)):.3g})")
    err = float(np.max(np.abs(rot.T @ rot - np.eye(3))))
    det = float(np.linalg.det(rot))
    if err > ORTHO_TOL or det <= 0:
        raise _fail(loc, f"{field} rotation is not orthonormal with det +1 "
                         f"(max |R^T R - I| = {err:.3g}, det = {det:.4g})")
    if np.max(np.abs(m[:3, 3])) > MAX_TRANSLATION:
        raise _fail(loc, f"{field} translation exceeds {MAX_TRANSLATION:g} in magnitude")
    return m


def _pose(value: Any, loc: str, field: str) -> np.ndarray:
    return _check_pose(_matrix(value, loc, field), loc, field)


def _check_ray_slope(fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                     loc: str) -> None:
    """Corner rays must stay finite in float32: bounds the field of view and the principal point."""
    slope = max(max(abs(cx), abs(width - cx)) / fx, max(abs(cy), abs(height - cy)) / fy)
    if slope > MAX_RAY_SLOPE:
        raise _fail(loc, f"fx/fy/cx/cy give a field of view too wide to render (corner ray slope "
                         f"{slope:.3g} > {MAX_RAY_SLOPE:g})")


def _camera(c2w: np.ndarray, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
            name: str, loc: str) -> Camera:
    """Build a Camera, turning its own CameraError into a PoseError that names file and frame."""
    _check_area(width, height, loc)
    _check_ray_slope(fx, fy, cx, cy, width, height, loc)
    try:
        return Camera(c2w, fx, fy, cx, cy, width, height, name)
    except CameraError as err:
        raise _fail(loc, str(err)) from None


def _get(frame: dict, doc: dict, key: str) -> Any:
    """A per-frame value, else the file's top-level value, else _MISSING."""
    if key in frame:
        return frame[key]
    return doc.get(key, _MISSING)


# --------------------------------------------------------------------------- our schema


def _default(default_camera: dict | Camera | None, where: str = "default_camera"
             ) -> tuple[Camera | None, bool]:
    """Parse a default camera (may lack a pose) -> (camera or None, whether it has a pose)."""
    if default_camera is None:
        return None, False
    if isinstance(default_camera, Camera):
        return default_camera, True
    if not isinstance(default_camera, dict):
        raise _fail(where, f"must be a JSON object, got {_json_kind(default_camera)}")
    has_pose = "camera_to_world" in default_camera
    obj = default_camera if has_pose else {**default_camera, "camera_to_world": np.eye(4).tolist()}
    return _resolve_ours(obj, None, where, ()), has_pose


def _resolve_ours(obj: Any, default: Camera | None, loc: str, allow_extra: Collection[str],
                  default_has_pose: bool = False) -> Camera:
    """One camera in our schema; missing fields come from ``default`` (see docs/camera_json.md)."""
    if not isinstance(obj, dict):
        raise _fail(loc, f"camera must be a JSON object, got {_json_kind(obj)}")
    unknown = sorted(set(obj) - OUR_CAMERA_KEYS - set(allow_extra))
    if unknown:
        raise _fail(loc, f"unknown field {unknown[0]!r} (expected some of "
                         f"{', '.join(sorted(OUR_CAMERA_KEYS))})")
    name = obj.get("name", "")
    if not isinstance(name, str):
        raise _fail(loc, f"name must be a string, got {_json_kind(name)}")

    # Size: given, or the default's, or one side given and the other kept in the default's aspect.
    w = _size(obj["width"], loc, "width") if "width" in obj else None
    h = _size(obj["height"], loc, "height") if "height" in obj else None
    if w is None or h is None:
        if default is None:
            missing = "width" if w is None else "height"
            raise _fail(loc, f"{missing} is required (there is no default camera)")
        if w is None and h is None:
            w, h = default.width, default.height
        elif w is None:
            w = max(1, round(h * default.width / default.height))
        else:
            h = max(1, round(w * default.height / default.width))
    _check_area(w, h, loc)

    # Intrinsics: explicit, or from fov_y, or the default resized to (w, h). A single given focal
    # keeps the default's pixel aspect (square pixels without a default).
    base = None
    if default is not None:
        base = default if (default.width, default.height) == (w, h) else default.resized(w, h)
    aspect = base.fx / base.fy if base is not None else 1.0
    has_focal = "fx" in obj or "fy" in obj
    if has_focal and "fov_y" in obj:
        raise _fail(loc, "give either fx/fy or fov_y, not both")
    if "fov_y" in obj:
        fy = _focal_from_fov(math.radians(_angle(obj["fov_y"], loc, "fov_y", 180.0, "degrees")), h)
        fx = fy * aspect
    elif has_focal:
        fx = _positive(obj["fx"], loc, "fx") if "fx" in obj else None
        fy = _positive(obj["fy"], loc, "fy") if "fy" in obj else None
        fx = fy * aspect if fx is None else fx
        fy = fx / aspect if fy is None else fy
    elif base is not None:
        fx, fy = base.fx, base.fy
    else:
        raise _fail(loc, "needs fx/fy or fov_y (there is no default camera)")
    cx = _number(obj["cx"], loc, "cx") if "cx" in obj else (base.cx if base else 0.5 * w)
    cy = _number(obj["cy"], loc, "cy") if "cy" in obj else (base.cy if base else 0.5 * h)

    if "camera_to_world" in obj:
        c2w = _pose(obj["camera_to_world"], loc, "camera_to_world")
    elif default is not None and default_has_pose:
        c2w = default.c2w
    else:
        raise _fail(loc, "camera_to_world is required")
    return _camera(c2w, fx, fy, cx, cy, w, h, name, loc)


def parse_camera_dict(obj: Any, default_camera: dict | Camera | None = None, where: str = "", *,
                      allow_extra: Collection[str] = ()) -> Camera:
    """One camera in our JSON schema (e.g. an HTTP request body) -> Camera.

    Args:
        obj: the parsed JSON object (see docs/camera_json.md).
        default_camera: a camera in the same schema (the model's ``scene.default_camera``); its
            size, intrinsics and (if present) pose fill whatever ``obj`` leaves out.
        where: prefix for error messages, e.g. "request body".
        allow_extra: further keys that may appear in ``obj`` and are ignored (others are errors).
    Raises:
        PoseError naming ``where`` and the field.
    """
    default, has_pose = _default(default_camera)
    return _resolve_ours(obj, default, where, allow_extra, has_pose)


def camera_to_json(cam: Camera) -> dict:
    """A Camera as a JSON-able dict in our schema (exact: parse_camera_dict inverts it)."""
    out = cam.to_dict()
    if cam.name:
        out["name"] = cam.name
    return out


def _parse_ours(doc: dict, loc: str, default: Camera | None, has_pose: bool) -> list[Camera]:
    if "cameras" not in doc:
        return [_resolve_ours(doc, default, loc, (), has_pose)]
    unknown = sorted(set(doc) - OUR_PATH_KEYS)
    if unknown:
        raise _fail(loc, f"unknown field {unknown[0]!r} beside 'cameras'")
    if "fps" in doc:
        _positive(doc["fps"], loc, "fps")
    cams = doc["cameras"]
    if not isinstance(cams, list):
        raise _fail(loc, f"cameras must be a list, got {_json_kind(cams)}")
    if not cams:
        raise _fail(loc, "cameras is empty")
    return [_resolve_ours(c, default, f"{loc}: frame {i}", (), has_pose) for i, c in enumerate(cams)]


# --------------------------------------------------------------------------- foreign formats


def _frame_objects(doc: dict, key: str, pose_key: str, loc_file: str):
    """Yield (index, location, frame) of a non-empty list of frame objects that carry pose_key."""
    frames = doc[key]
    if not isinstance(frames, list):
        raise _fail(loc_file, f"{key} must be a list, got {_json_kind(frames)}")
    if not frames:
        raise _fail(loc_file, f"{key} is empty")
    for i, frame in enumerate(frames):
        loc = f"{loc_file}: frame {i}"
        if not isinstance(frame, dict):
            raise _fail(loc, f"frame must be a JSON object, got {_json_kind(frame)}")
        if pose_key not in frame:
            raise _fail(loc, f"{pose_key} is missing")
        yield i, loc, frame


def _parse_transforms(doc: dict, loc_file: str, default: Camera | None,
                      override: tuple[int | None, int | None]) -> list[Camera]:
    """Blender / nerfstudio / instant-ngp transforms.json (per-frame values beat top-level ones)."""
    cams = []
    for i, loc, frame in _frame_objects(doc, "frames", "transform_matrix", loc_file):
        c2w = _pose(frame["transform_matrix"], loc, "transform_matrix")
        model = _get(frame, doc, "camera_model")
        if model is not _MISSING and not is_pinhole_model(model):
            raise _fail(loc, f"camera_model {model!r} is not a pinhole model ({', '.join(PINHOLE_MODELS)})")

        fl_x, fl_y = _get(frame, doc, "fl_x"), _get(frame, doc, "fl_y")
        pixel_focal = fl_x is not _MISSING or fl_y is not _MISSING
        w, h = _get(frame, doc, "w"), _get(frame, doc, "h")
        if (w is _MISSING) != (h is _MISSING):
            raise _fail(loc, f"{'w' if w is _MISSING else 'h'} is missing (w and h go together)")
        if w is not _MISSING:
            w, h = _size(w, loc, "w"), _size(h, loc, "h")
        elif pixel_focal:
            raise _fail(loc, "w and h are required with fl_x/fl_y (focal lengths are in pixels)")
        elif override[0] is not None and override[1] is not None:
            w, h = override          # fov-based intrinsics: build at the size asked for
        elif default is not None:
            w, h = default.width, default.height
        else:
            w = h = BLENDER_DEFAULT_SIZE
        _check_area(w, h, loc)

        if pixel_focal:
            fx = _positive(fl_x, loc, "fl_x") if fl_x is not _MISSING else None
            fy = _positive(fl_y, loc, "fl_y") if fl_y is not _MISSING else fx
            fx = fy if fx is None else fx
        elif _get(frame, doc, "camera_angle_x") is not _MISSING:
            ax = _angle(_get(frame, doc, "camera_angle_x"), loc, "camera_angle_x", math.pi, "radians")
            fx = _focal_from_fov(ax, w)
            ay = _get(frame, doc, "camera_angle_y")
            fy = fx if ay is _MISSING else _focal_from_fov(
                _angle(ay, loc, "camera_angle_y", math.pi, "radians"), h)
        elif default is not None:
            base = default if (default.width, default.height) == (w, h) else default.resized(w, h)
            fx, fy = base.fx, base.fy
        else:
            raise _fail(loc, "no intrinsics: needs fl_x/fl_y or camera_angle_x")
        cx, cy = _get(frame, doc, "cx"), _get(frame, doc, "cy")
        cx = 0.5 * w if cx is _MISSING else _number(cx, loc, "cx")
        cy = 0.5 * h if cy is _MISSING else _number(cy, loc, "cy")
        name = frame.get("file_path")
        name = name if isinstance(name, str) else f"{i:04d}"
        cams.append(_camera(c2w, fx, fy, cx, cy, w, h, name, loc))
    return cams


def _parse_camera_path(doc: dict, loc_file: str) -> list[Camera]:
    """nerfstudio camera_path.json: fov is vertical (degrees) against render_height."""
    kind = doc.get("camera_type", "perspective")
    if not isinstance(kind, str) or kind.lower() != "perspective":
        raise _fail(loc_file, f"camera_type {kind!r} is not supported (only 'perspective')")
    for key in ("render_width", "render_height"):
        if key not in doc:
            raise _fail(loc_file, f"{key} is missing")
    w = _size(doc["render_width"], loc_file, "render_width")
    h = _size(doc["render_height"], loc_file, "render_height")
    _check_area(w, h, loc_file)
    cams = []
    for i, loc, frame in _frame_objects(doc, "camera_path", "camera_to_world", loc_file):
        c2w = _pose(frame["camera_to_world"], loc, "camera_to_world")
        if "aspect" in frame:
            _positive(frame["aspect"], loc, "aspect")  # informational: the size is render_width/height
        if "nerdf_intrinsics" in frame:
            # Our extension (write_camera_path) for cameras a single vertical fov cannot describe.
            intr = frame["nerdf_intrinsics"]
            if not isinstance(intr, dict):
                raise _fail(loc, f"nerdf_intrinsics must be an object, got {_json_kind(intr)}")
            for key in ("fx", "fy", "cx", "cy"):
                if key not in intr:
                    raise _fail(loc, f"nerdf_intrinsics.{key} is missing")
            fx = _positive(intr["fx"], loc, "nerdf_intrinsics.fx")
            fy = _positive(intr["fy"], loc, "nerdf_intrinsics.fy")
            cx = _number(intr["cx"], loc, "nerdf_intrinsics.cx")
            cy = _number(intr["cy"], loc, "nerdf_intrinsics.cy")
        else:
            if "fov" not in frame:
                raise _fail(loc, "fov is missing")
            fx = fy = _focal_from_fov(math.radians(_angle(frame["fov"], loc, "fov", 180.0, "degrees")), h)
            cx, cy = 0.5 * w, 0.5 * h
        cams.append(_camera(c2w, fx, fy, cx, cy, w, h, f"{i:04d}", loc))
    return cams


def _parse_llff(path: Path, loc_file: str) -> list[Camera]:
    """LLFF poses_bounds.npy: rows of 3x5 [down, right, back, t, hwf] + 2 bounds, file's frame."""
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises many kinds (ValueError, EOFError, OSError, ...)
        raise _fail(loc_file, f"not a readable .npy array ({type(err).__name__}: {err})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise _fail(loc_file, "poses_bounds must be a numeric array")
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise _fail(loc_file, f"poses_bounds must have shape (N, 17), got {arr.shape}")
    if arr.shape[0] == 0:
        raise _fail(loc_file, "poses_bounds has no poses")
    arr = arr.astype(np.float64)
    cams = []
    for i, row in enumerate(arr):
        loc = f"{loc_file}: frame {i}"
        if not np.all(np.isfinite(row[:15])):
            raise _fail(loc, "pose has non-finite numbers")
        if not np.all(np.isfinite(row[15:])):
            raise _fail(loc, "bounds have non-finite numbers")
        m = row[:15].reshape(3, 5)
        c2w = llff_to_opengl(m[None])[0]
        _check_pose(c2w, loc, "pose")
        height, width, focal = m[:, 4]
        h = _size(round(height) if abs(height - round(height)) < 1e-3 else height, loc, "hwf height")
        w = _size(round(width) if abs(width - round(width)) < 1e-3 else width, loc, "hwf width")
        f = _positive(focal, loc, "hwf focal")
        cams.append(_camera(c2w, f, f, 0.5 * w, 0.5 * h, w, h, f"{i:03d}", loc))
    return cams


# --------------------------------------------------------------------------- load_poses


def _similarity(world_from_file: Any) -> tuple[float, np.ndarray, np.ndarray]:
    """Split a 4x4 similarity transform into (scale, rotation [3,3], translation [3])."""
    try:
        m = np.asarray(world_from_file, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise PoseError(f"world_from_file must be a 4x4 numeric matrix ({err})") from None
    if m.shape != (4, 4):
        raise PoseError(f"world_from_file must be 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise PoseError("world_from_file has non-finite entries")
    if np.max(np.abs(m[3] - [0, 0, 0, 1])) > BOTTOM_ROW_TOL:
        raise PoseError(f"world_from_file bottom row must be [0, 0, 0, 1], got {m[3].tolist()}")
    det = np.linalg.det(m[:3, :3])
    if det <= 0:
        raise PoseError(f"world_from_file must keep handedness (det {det:.4g} <= 0)")
    scale = float(np.cbrt(det))
    rot = m[:3, :3] / scale
    if np.max(np.abs(rot.T @ rot - np.eye(3))) > ORTHO_TOL:
        raise PoseError("world_from_file must be a rotation, uniform scale and translation")
    return scale, rot, m[:3, 3]


def _to_world(cams: list[Camera], world_from_file: Any, loc_file: str) -> list[Camera]:
    """Map cameras into a model's frame: x_world = s R x_file + t (depth units scale by s)."""
    if world_from_file is None:
        return cams
    scale, rot, trans = _similarity(world_from_file)
    out = []
    for i, cam in enumerate(cams):
        c2w = np.eye(4)
        c2w[:3, :3] = rot @ cam.c2w[:3, :3]
        with np.errstate(over="ignore", invalid="ignore"):  # caught by the check below
            c2w[:3, 3] = scale * rot @ cam.c2w[:3, 3] + trans
        if not np.all(np.isfinite(c2w)):
            raise _fail(f"{loc_file}: frame {i}", "world_from_file @ pose overflows")
        _check_pose(c2w, f"{loc_file}: frame {i}", "world_from_file @ pose")
        out.append(Camera(c2w, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.name))
    return out


def to_model_frame(cameras: Sequence[Camera], world_from_file: Any, where: str = ""
                   ) -> list[Camera]:
    """Cameras in a capture's frame -> the model's frame (x_model = world_from_file @ x_file);
    rotations stay orthonormal, intrinsics unchanged. Raises PoseError naming ``where``."""
    if world_from_file is None:
        raise _fail(where, "world_from_file is required to map poses from the capture's frame")
    return _to_world(list(cameras), world_from_file, where)


def _override_size(width: Any, height: Any) -> tuple[int | None, int | None]:
    w = None if width is None else _size(width, "", "width override")
    h = None if height is None else _size(height, "", "height override")
    return w, h


def _resize(cams: list[Camera], size: tuple[int | None, int | None], loc_file: str) -> list[Camera]:
    """Apply a width/height override: intrinsics scale with the size (Camera.resized); with only one
    side given, the other keeps each camera's aspect ratio."""
    w, h = size
    if w is None and h is None:
        return cams
    out = []
    for i, cam in enumerate(cams):
        cw = w if w is not None else max(1, round(h * cam.width / cam.height))
        ch = h if h is not None else max(1, round(w * cam.height / cam.width))
        loc = f"{loc_file}: frame {i}"
        _size(cw, loc, "width"), _size(ch, loc, "height")
        if (cw, ch) == (cam.width, cam.height):
            out.append(cam)
            continue
        try:  # scaling can overflow intrinsics that were finite (fx = 1e308 at width 1)
            r = cam.resized(cw, ch)
        except CameraError as err:
            raise _fail(loc, f"at the size {cw}x{ch} asked for: {err}") from None
        out.append(_camera(r.c2w, r.fx, r.fy, r.cx, r.cy, cw, ch, cam.name, loc))
    return out


def at_size(cameras: Sequence[Camera], width: int, height: int, loc_file: str = ""
            ) -> list[Camera]:
    """Cameras rendered at a model's training size ``width`` x ``height``: a camera of (about) that
    aspect ratio gets exactly that size, any other keeps its aspect at that height; intrinsics
    scale with the size (Camera.resized). Used for the sizes of capture files (nerdf-render)."""
    out = []
    for i, cam in enumerate(cameras):
        w = max(1, round(height * cam.width / cam.height))
        size = (width, height) if abs(w - width) <= 1 else (w, height)
        out += _resize([cam], size, f"{loc_file}: frame {i}" if loc_file else f"frame {i}")
    return out


def _read_json(path: Path, loc_file: str) -> Any:
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise _fail(loc_file, f"not UTF-8 text ({err.reason} at byte {err.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise _fail(loc_file, f"malformed JSON: {err.msg} at line {err.lineno} column {err.colno}") from None
    except RecursionError:
        raise _fail(loc_file, "malformed JSON: nested too deeply") from None


def detect_format(doc: Any) -> str:
    """Which of FORMATS a parsed JSON document is; raises PoseError (without a file name) if none."""
    if not isinstance(doc, dict):
        raise PoseError(f"a pose file must hold a JSON object, got {_json_kind(doc)}")
    if "camera_path" in doc:
        return "nerfstudio camera_path"
    if "frames" in doc:
        pixel = any(k in doc for k in ("fl_x", "fl_y")) or any(
            isinstance(f, dict) and ("fl_x" in f or "fl_y" in f) for f in
            (doc["frames"] if isinstance(doc["frames"], list) else []))
        return "nerfstudio transforms" if pixel else "blender transforms"
    if "cameras" in doc:
        return "nerdf camera list"
    if "camera_to_world" in doc or (doc and set(doc) <= OUR_CAMERA_KEYS):
        return "nerdf camera json"
    # Keys are quoted the way JSON writes them (escapes visible, 40 characters at most): a key
    # holding a newline must not break the one-line error.
    keys = ", ".join(json.dumps(str(k))[:40] for k in sorted(map(str, doc))[:8]) or "none"
    raise PoseError(f"unknown pose format (top-level keys: {keys}); expected one of "
                    f"{', '.join(FORMATS)}")


def _read_pose_file(path: str | os.PathLike, default: Camera | None, has_pose: bool,
                    size: tuple[int | None, int | None]
                    ) -> tuple[str, list[Camera], str | None, Any]:
    """(format, cameras in the file's own frame, the frame the file declares or None, the frame
    rate it declares or None: a camera_path's or a camera list's top-level ``fps``)."""
    p = Path(path)
    loc_file = str(path)
    try:
        with open(p, "rb") as fh:
            magic = fh.read(len(_NPY_MAGIC))
    except OSError as err:
        raise _fail(loc_file, f"cannot read ({err.strerror or err})") from None
    if magic == _NPY_MAGIC:
        return "llff poses_bounds.npy", _parse_llff(p, loc_file), None, None
    doc = _read_json(p, loc_file)
    try:
        fmt = detect_format(doc)
    except PoseError as err:
        raise _fail(loc_file, str(err)) from None
    declared = None
    if fmt == "nerfstudio camera_path":
        declared = doc.get(FRAME_KEY)
        if declared is not None and declared not in ("model", "capture"):
            raise _fail(loc_file, f"{FRAME_KEY} must be 'model' or 'capture', got {declared!r:.40}")
        cams = _parse_camera_path(doc, loc_file)
    elif fmt.endswith("transforms"):
        cams = _parse_transforms(doc, loc_file, default, size)
    else:
        cams = _parse_ours(doc, loc_file, default, has_pose)
    # The declared frame rate as written: only a video needs it, and checks it (video.check_fps).
    fps = doc.get("fps") if fmt in ("nerfstudio camera_path", "nerdf camera list") else None
    return fmt, cams, declared, fps


def load_poses(path: str | os.PathLike, default_camera: dict | Camera | None = None,
               width: int | None = None, height: int | None = None,
               world_from_file: Any = None) -> list[Camera]:
    """Read a pose file of any supported format (see the module docstring) -> cameras.

    Args:
        path: the file; its format is detected from its content.
        default_camera: a camera in our schema (a model's ``scene.default_camera``) filling
            intrinsics/size a file leaves out (our schema, and Blender files without w/h).
        width, height: render size override; intrinsics scale with it (Camera.resized). Give one
            and the other follows each camera's aspect ratio.
        world_from_file: optional 4x4 similarity (rotation, uniform scale, translation) mapping the
            file's world frame into the model's (e.g. LLFF recentring); poses become
            ``[R_w R | s R_w t + t_w]``, so their rotations stay orthonormal. None: the poses are
            used as they are (load_pose_file chooses it from the file's format).
    Returns:
        list of Camera (c2w OpenGL camera-to-world), at least one.
    Raises:
        PoseError naming the file, the frame index and the field.
    """
    size = _override_size(width, height)
    default, has_pose = _default(default_camera)
    _, cams, _, _ = _read_pose_file(path, default, has_pose, size)
    return _resize(_to_world(cams, world_from_file, str(path)), size, str(path))


@dataclass(frozen=True)
class PoseFile:
    """What load_pose_file read: the cameras (in the model's frame), the file's format (one of
    FORMATS), the frame its poses were taken to be in ("model" or "capture") and the frame rate
    the file declares, unchecked (None if it declares none)."""

    cameras: list[Camera]
    format: str
    frame: str
    fps: Any = None


def resolve_pose_frame(requested: str, fmt: str, world_from_file: Any,
                       declared: str | None = None, where: str = "") -> str:
    """The frame ("model" or "capture") poses of a file of format ``fmt`` are in.

    Args:
        requested: "auto", "model" or "capture". "auto": the frame the file declares (a
            camera_path.json written by write_camera_path), else "capture" for CAPTURE_FORMATS
            when the model carries a world_from_file, else "model".
        world_from_file: the model's ``scene.world_from_file`` (None: the model does not know its
            capture's frame).
        declared: the file's own ``nerdf_frame``, if any.
    Raises:
        PoseError for an unknown request, and for "capture" (asked for, or declared by the file)
        when the model has no world_from_file.
    """
    if requested not in POSE_FRAMES:
        raise _fail(where, f"pose frame must be one of {', '.join(POSE_FRAMES)}, got "
                           f"{requested!r:.40}")
    if requested == "auto":
        if declared is not None:
            requested = declared
        else:
            capture = fmt in CAPTURE_FORMATS and world_from_file is not None
            return "capture" if capture else "model"
    if requested == "capture" and world_from_file is None:
        raise _fail(where, "poses in the capture's frame need the model's scene.world_from_file, "
                           "which this model does not carry (exported before it was recorded, "
                           "or not trained on a capture); give poses in the model's frame "
                           "(pose frame 'model')")
    return requested


def load_pose_file(path: str | os.PathLike, *, frame: str = "auto", world_from_file: Any = None,
                   default_camera: dict | Camera | None = None, width: int | None = None,
                   height: int | None = None) -> PoseFile:
    """Read a pose file and bring its poses into the model's frame.

    Args:
        frame: "auto" | "model" | "capture" (see resolve_pose_frame).
        world_from_file: the model's ``scene.world_from_file`` (x_model = M @ x_file) or None.
        default_camera, width, height: as for load_poses.
    Returns:
        PoseFile(cameras in the model's frame, format, frame used).
    Raises:
        PoseError naming the file (and frame index and field).
    """
    size = _override_size(width, height)
    default, has_pose = _default(default_camera)
    fmt, cams, declared, fps = _read_pose_file(path, default, has_pose, size)
    used = resolve_pose_frame(frame, fmt, world_from_file, declared, str(path))
    cams = _to_world(cams, world_from_file if used == "capture" else None, str(path))
    return PoseFile(_resize(cams, size, str(path)), fmt, used, fps)


# --------------------------------------------------------------------------- file facts


# Formats whose image sizes are those of the capture's photos (LLFF hwf, a transforms.json's w/h),
# not a render request (our camera JSON's width/height, a camera_path's render_width/height):
# nerdf-render renders them at the model's training size unless told otherwise (at_size).
CAPTURE_SIZED_FORMATS = ("blender transforms", "nerfstudio transforms", "llff poses_bounds.npy")


# --------------------------------------------------------------------------- writing


def _is_plain(cam: Camera) -> bool:
    """Square pixels and a centred principal point: one vertical fov describes the camera."""
    return (math.isclose(cam.fx, cam.fy, rel_tol=1e-12)
            and math.isclose(cam.cx, 0.5 * cam.width, rel_tol=0, abs_tol=1e-9)
            and math.isclose(cam.cy, 0.5 * cam.height, rel_tol=0, abs_tol=1e-9))


def write_camera_path(path: str | os.PathLike, cameras: Sequence[Camera], fps: float = 30.0,
                      frame: str | None = "model") -> None:
    """Write cameras as a nerfstudio camera_path.json (readable by load_poses and ns-render).

    ``frame`` ("model", "capture" or None) is written as ``nerdf_frame``, so nerdf-render's
    "auto" pose frame reads the file in the frame it was made in (nerfstudio ignores the key);
    the default "model" fits paths made from a dataset's loaded cameras or a model's metadata.
    All cameras must share one size. A camera that is not plain (fx != fy or an off-centre
    principal point) also gets a ``nerdf_intrinsics`` {fx, fy, cx, cy} entry, which load_poses
    prefers over ``fov``; nerfstudio ignores it.
    """
    if not cameras:
        raise PoseError(f"{path}: no cameras to write")
    fps = _positive(fps, str(path), "fps")
    if frame not in (None, "model", "capture"):
        raise PoseError(f"{path}: frame must be 'model', 'capture' or None, got {frame!r:.40}")
    w, h = cameras[0].width, cameras[0].height
    frames = []
    for i, cam in enumerate(cameras):
        if (cam.width, cam.height) != (w, h):
            raise PoseError(f"{path}: frame {i}: size {cam.width}x{cam.height} differs from "
                            f"frame 0's {w}x{h} (camera_path has one render size)")
        entry = {
            "camera_to_world": [float(x) for x in cam.c2w.reshape(-1)],
            "fov": math.degrees(2.0 * math.atan(0.5 * h / cam.fy)),
            "aspect": w / h,
        }
        if not _is_plain(cam):
            entry["nerdf_intrinsics"] = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
        frames.append(entry)
    doc = {
        "camera_type": "perspective",
        "render_width": w,
        "render_height": h,
        "fps": fps,
        "seconds": len(frames) / fps,
        "camera_path": frames,
    }
    if frame is not None:
        doc[FRAME_KEY] = frame
    write_text_atomic(path, json.dumps(doc, indent=1) + "\n")


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write a text file through a temp file beside it and a rename.

    A full disk or an unwritable folder raises OSError naming ``path`` and leaves the previous
    file (if any) as it was, with no temp file behind.
    """
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise OSError(f"{path}: cannot write to the folder {path.parent} "
                      f"({err.strerror or err})") from None
    try:
        os.fchmod(fd, 0o644)  # what write_text gave (mkstemp's 0600 would hide it from others)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(f"{path}: cannot write ({err.strerror or err}); the previous file, if "
                      f"any, is unchanged") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------- path generators


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not n > 1e-9:
        raise PoseError(f"{what} is degenerate (zero length)")
    return v / n


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[4, 4] OpenGL camera-to-world at ``eye`` looking at ``target`` (its -z axis), y towards ``up``."""
    z = _unit(np.asarray(eye, np.float64) - target, "look_at: eye - target")
    x = _unit(np.cross(up, z), "look_at: up x view direction (up is parallel to the view)")
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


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
    z = _unit(c2ws[:, :3, 2].mean(0), "average_pose: mean view axis")
    x = np.cross(c2ws[:, :3, 1].mean(0), z)
    if not np.linalg.norm(x) > 1e-6:
        right = c2ws[0, :3, 0]
        x = right - (right @ z) * z
    x = _unit(x, "average_pose: mean up x mean view axis")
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
    focus_depth = _positive(focus_depth, "spiral_path", "focus_depth")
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
    near = _positive(near, "focus_depth_from_bounds", "near")
    far = _positive(far, "focus_depth_from_bounds", "far")
    return 1.0 / ((1.0 - weight) / near + weight / far)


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
    e1 = _unit(start, "orbit_path: start azimuth")
    e2 = np.cross(up, e1)
    out = []
    for k, phi in enumerate(np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)):
        direction = np.cos(elevation) * (np.cos(phi) * e1 + np.sin(phi) * e2) + np.sin(elevation) * up
        out.append(_like(cameras[0], look_at(centre + r * direction, centre, up), f"orbit_{k:04d}"))
    return out
