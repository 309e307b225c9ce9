"""Capture files -> the views they state, torch-free: one reader per format, shared by the
training loader (``train/datasets.py``) and the renderer (``runtime/poses.py``, nerdf-render and
nerdf-serve), so that both see the same cameras in the same frame.

Formats (the names are ``CaptureFile.format``):

- ``llff poses_bounds.npy``: an (N, 17) array; each row a 3x5 [down, right, back, translation,
  hwf] matrix and the view's near/far depth bounds.
- ``blender transforms``: ``transforms_<split>.json``, ``camera_angle_x`` (horizontal fov, radians)
  and ``frames[].transform_matrix``.
- ``nerfstudio transforms``: ``transforms.json`` with pixel intrinsics ``fl_x, fl_y, cx, cy, w,
  h`` at the top level or per frame, ``camera_model`` and distortion ``k1..k4, p1, p2``, and
  optional ``train_filenames`` / ``val_filenames`` / ``test_filenames``.
- ``instant-ngp transforms``: the same keys plus instant-ngp's own (``is_fisheye``,
  ``aabb_scale``, per-frame ``sharpness``); ``is_fisheye`` is read, never dropped.
- ``nerfstudio camera_path``: ``render_width, render_height, camera_path[].camera_to_world`` (16
  numbers, row-major) and ``fov`` (vertical, degrees).
- ``idr cameras.npz``: IDR / NeuS / VolSDF / MonoSDF object captures, ``world_mat_i`` (the 4x4
  projection K [R | t] of view i) and ``scale_mat_i`` (the similarity taking the unit sphere
  around the object into the world); the reader decomposes each projection into a pose and
  pinhole intrinsics.

A reader states what the file says: poses as camera-to-world 4x4 matrices with OpenGL axes
(``nerdf.runtime.cameras``) *in the file's frame*, intrinsics as the file gives them (pixels, or
a field of view to be resolved against an image size), the lens model and its distortion. It
neither moves poses into a model's frame nor reads images; both callers do that their own way.

Every failure raises PoseError naming the file, the frame and the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .cameras import Camera
from .checks import (
    PoseError,
    angle,
    check_pose,
    fail,
    focal_from_fov,
    json_kind,
    make_camera,
    number,
    pose,
    positive,
    side,
)

LLFF = "llff poses_bounds.npy"
BLENDER = "blender transforms"
NERFSTUDIO = "nerfstudio transforms"
INSTANT_NGP = "instant-ngp transforms"
CAMERA_PATH = "nerfstudio camera_path"
IDR = "idr cameras.npz"
CAPTURE_FORMATS = (BLENDER, NERFSTUDIO, INSTANT_NGP, CAMERA_PATH, LLFF, IDR)
TRANSFORMS_FORMATS = (BLENDER, NERFSTUDIO, INSTANT_NGP)

# Lens models (COLMAP / nerfstudio names). Pinhole models need nothing done; the others are
# pinhole plus distortion, which training undistorts (train/undistort.py) and the renderer
# refuses unless told to render the pinhole part.
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
RADIAL_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
FISHEYE_MODELS = ("OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "FISHEYE")
CAMERA_MODELS = PINHOLE_MODELS + RADIAL_MODELS + FISHEYE_MODELS
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
# instant-ngp keys that mark its flavour of transforms.json.
INSTANT_NGP_KEYS = ("is_fisheye", "aabb_scale", "enable_depth_loading", "integer_depth_scale")
# Keys a transforms.json may carry that describe the file's own world frame or a viewer's box,
# not the cameras; the loaders report them as ignored rather than silently drop them.
FRAME_KEYS = ("applied_transform", "aabb_scale", "scale", "offset")
FRAME_KEY = "nerdf_frame"        # camera_path.json: which frame write_camera_path wrote
NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGIC = b"PK\x03\x04"        # an .npz is a zip archive
MAX_SKEW = 1e-3                  # |K[0, 1]| / fx an IDR projection may have (we model no skew)
_MISSING = object()


@dataclass(frozen=True)
class CaptureView:
    """One view as the file states it.

    Attributes:
        c2w: [4, 4] camera-to-world, OpenGL axes, the file's frame (checked orthonormal).
        where: "FILE: frame i", for messages.
        name: the frame's file_path or its index.
        image: the image path as written in the file (transforms ``file_path``), or None.
        size: (width, height) the file states, or None.
        focal: (fx, fy) in pixels at ``size``, or None.
        fov: (horizontal, vertical or None) field of view in radians, when the file gives angles.
        centre: (cx, cy) in pixels at ``size``, or None for the image centre.
        camera_model: the lens model the file names (upper case), or None.
        distortion: the non-zero distortion coefficients (DISTORTION_KEYS).
        fisheye: a fisheye lens (a fisheye camera_model or instant-ngp's is_fisheye).
    """

    c2w: np.ndarray
    where: str
    name: str
    image: str | None = None
    size: tuple[int, int] | None = None
    focal: tuple[float, float] | None = None
    fov: tuple[float, float | None] | None = None
    centre: tuple[float, float] | None = None
    camera_model: str | None = None
    distortion: dict[str, float] = field(default_factory=dict)
    fisheye: bool = False

    @property
    def has_intrinsics(self) -> bool:
        return self.focal is not None or self.fov is not None

    @property
    def is_pinhole(self) -> bool:
        """No distortion to undo: the pinhole part is the whole camera."""
        return not self.fisheye and not self.distortion

    def lens(self) -> str:
        """The lens, for messages: e.g. "camera_model OPENCV, distortion {'k1': 0.02}"."""
        parts = [f"camera_model {self.camera_model}"] if self.camera_model else []
        if self.fisheye:
            parts.append("fisheye")
        if self.distortion:
            parts.append(f"distortion {self.distortion}")
        return ", ".join(parts) or "pinhole"

    def intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) of this view's pinhole part at an image of ``width`` x ``height``.

        Pixel intrinsics scale from the stated size; field-of-view angles resolve against the
        given size. Raises PoseError when the view has neither.
        """
        sx, sy = 1.0, 1.0
        if self.size is not None:
            sx, sy = width / self.size[0], height / self.size[1]
        if self.focal is not None:
            fx, fy = self.focal[0] * sx, self.focal[1] * sy
        elif self.fov is not None:
            fx = focal_from_fov(self.fov[0], width)
            fy = fx if self.fov[1] is None else focal_from_fov(self.fov[1], height)
        else:
            raise fail(self.where, "no intrinsics: needs fl_x/fl_y or camera_angle_x")
        if self.centre is None:
            cx, cy = 0.5 * width, 0.5 * height
        else:
            cx, cy = self.centre[0] * sx, self.centre[1] * sy
        return fx, fy, cx, cy

    def camera(self, width: int | None = None, height: int | None = None,
               c2w: np.ndarray | None = None) -> Camera:
        """The pinhole Camera of this view at a size (default: the stated one) and pose
        (default: the file's)."""
        if width is None or height is None:
            if self.size is None:
                raise fail(self.where, "w and h are missing (the image size is unknown)")
            width, height = self.size
        fx, fy, cx, cy = self.intrinsics(width, height)
        return make_camera(self.c2w if c2w is None else c2w, fx, fy, cx, cy, width, height,
                           self.name, self.where)


@dataclass(frozen=True)
class CaptureFile:
    """What one capture file states.

    Attributes:
        path: the file.
        format: one of CAPTURE_FORMATS.
        views: the views, in file order.
        bounds: LLFF's [N, 2] near/far depth bounds (file units), else None.
        split_files: nerfstudio's ``{split: [file name, ...]}`` lists, else None.
        normalisation: a similarity the capture itself defines for its content, x_normalised =
            normalisation @ x_file (IDR's inverse scale_mat: the object inside the unit sphere),
            else None.
        fps: the frame rate the file declares, unchecked (camera_path), else None.
        declared_frame: a camera_path's ``nerdf_frame`` ("model" or "capture"), else None.
        frame_keys: keys of FRAME_KEYS the file has (read, not applied).
    """

    path: Path
    format: str
    views: list[CaptureView]
    bounds: np.ndarray | None = None
    split_files: dict[str, list[str]] | None = None
    normalisation: np.ndarray | None = None
    fps: Any = None
    declared_frame: str | None = None
    frame_keys: tuple[str, ...] = ()


# ----------------------------------------------------------------------------- LLFF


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


def llff_row(c2w: np.ndarray, hwf: tuple[float, float, float],
             bounds: tuple[float, float]) -> np.ndarray:
    """One poses_bounds.npy row [17], the inverse of what read_llff reads: an OpenGL c2w [4, 4]
    (the file's frame) as the 3x5 block [down, right, back | translation | hwf] row-major, hwf =
    (height, width, focal) in pixels, then the view's (near, far) depth bounds. numpy only, so
    the SfM writer and the built-in scenes write their rows through this one."""
    r = np.asarray(c2w, np.float64)[:3]
    block = np.stack([-r[:, 1], r[:, 0], r[:, 2], r[:, 3], np.asarray(hwf, np.float64)], axis=1)
    return np.concatenate([block.reshape(-1), np.asarray(bounds, np.float64)])


def _load_npy(path: Path, loc: str) -> Any:
    try:
        return np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises many kinds (ValueError, EOFError, OSError, ...)
        raise fail(loc, f"not a readable .npy/.npz file ({type(err).__name__}: {err})") from None


def _pixels(value: float, loc: str, field_name: str) -> int:
    """An image side stored as a float (LLFF hwf): integral to 1e-3 pixels."""
    rounded = round(value)
    return side(rounded if abs(value - rounded) < 1e-3 else value, loc, field_name)


def read_llff(path: str | Path) -> CaptureFile:
    """LLFF poses_bounds.npy -> views (size and focal from each row's hwf) and bounds."""
    path = Path(path)
    loc_file = str(path)
    arr = _load_npy(path, loc_file)
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise fail(loc_file, "poses_bounds must be a numeric array")
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise fail(loc_file, f"poses_bounds must have shape (N, 17) (15 pose/hwf numbers + 2 "
                             f"bounds per view), got {arr.shape}")
    if arr.shape[0] == 0:
        raise fail(loc_file, "poses_bounds has no poses")
    arr = arr.astype(np.float64)
    views = []
    for i, row in enumerate(arr):
        loc = f"{loc_file}: frame {i}"
        if not np.all(np.isfinite(row[:15])):
            raise fail(loc, "pose has non-finite numbers")
        if not np.all(np.isfinite(row[15:])):
            raise fail(loc, "bounds have non-finite numbers")
        m = row[:15].reshape(3, 5)
        c2w = check_pose(llff_to_opengl(m[None])[0], loc, "pose")
        height, width, focal = m[:, 4]
        size = (_pixels(width, loc, "hwf width"), _pixels(height, loc, "hwf height"))
        f = positive(focal, loc, "hwf focal")
        views.append(CaptureView(c2w, loc, f"{i:03d}", size=size, focal=(f, f)))
    return CaptureFile(path, LLFF, views, bounds=arr[:, 15:17].copy())


# ----------------------------------------------------------------------------- transforms.json


def _get(frame: dict, doc: dict, key: str) -> Any:
    """A per-frame value, else the file's top-level value, else _MISSING."""
    if key in frame:
        return frame[key]
    return doc.get(key, _MISSING)


def _frame_objects(doc: dict, key: str, pose_key: str, loc_file: str):
    """Yield (index, location, frame) of a non-empty list of frame objects that carry pose_key."""
    if key not in doc:
        raise fail(loc_file, f"key {key!r} is missing (a non-empty list of frames)")
    frames = doc[key]
    if not isinstance(frames, list):
        raise fail(loc_file, f"{key} must be a list, got {json_kind(frames)}")
    if not frames:
        raise fail(loc_file, f"{key} is empty")
    for i, frame in enumerate(frames):
        loc = f"{loc_file}: frame {i}"
        if not isinstance(frame, dict):
            raise fail(loc, f"frame must be a JSON object, got {json_kind(frame)}")
        if pose_key not in frame:
            raise fail(loc, f"{pose_key} is missing")
        yield i, loc, frame


def _lens(frame: dict, doc: dict, loc: str) -> tuple[str | None, dict[str, float], bool]:
    """(camera_model, non-zero distortion coefficients, fisheye) of a frame (per-frame keys win)."""
    model = _get(frame, doc, "camera_model")
    if model is _MISSING:
        model = None
    elif not isinstance(model, str) or model.upper() not in CAMERA_MODELS:
        raise fail(loc, f"camera_model {model!r:.40} is not a supported lens model (one of "
                        f"{', '.join(CAMERA_MODELS)})")
    else:
        model = model.upper()
    coeffs = {}
    for key in DISTORTION_KEYS:
        value = _get(frame, doc, key)
        if value is not _MISSING and number(value, loc, key) != 0.0:
            coeffs[key] = float(value)
    flag = _get(frame, doc, "is_fisheye")
    if flag is not _MISSING and not isinstance(flag, bool):
        raise fail(loc, f"is_fisheye must be true or false, got {json_kind(flag)}")
    fisheye = model in FISHEYE_MODELS or flag is True
    if model in PINHOLE_MODELS and coeffs:
        raise fail(loc, f"camera_model {model} has no distortion, but the file gives {coeffs}")
    return model, coeffs, fisheye


def _transforms_view(i: int, loc: str, frame: dict, doc: dict) -> CaptureView:
    c2w = pose(frame["transform_matrix"], loc, "transform_matrix")
    w, h = _get(frame, doc, "w"), _get(frame, doc, "h")
    if (w is _MISSING) != (h is _MISSING):
        raise fail(loc, f"{'w' if w is _MISSING else 'h'} is missing (w and h go together)")
    size = None if w is _MISSING else (side(w, loc, "w"), side(h, loc, "h"))

    focal = fov = None
    fl_x, fl_y = _get(frame, doc, "fl_x"), _get(frame, doc, "fl_y")
    if fl_x is not _MISSING or fl_y is not _MISSING:
        fx = positive(fl_x, loc, "fl_x") if fl_x is not _MISSING else None
        fy = positive(fl_y, loc, "fl_y") if fl_y is not _MISSING else fx
        focal = (fy if fx is None else fx, fy)
    elif _get(frame, doc, "camera_angle_x") is not _MISSING:
        ax = angle(_get(frame, doc, "camera_angle_x"), loc, "camera_angle_x", math.pi, "radians")
        ay = _get(frame, doc, "camera_angle_y")
        fov = (ax, None if ay is _MISSING else angle(ay, loc, "camera_angle_y", math.pi,
                                                     "radians"))
    cx, cy = _get(frame, doc, "cx"), _get(frame, doc, "cy")
    centre = None
    if cx is not _MISSING or cy is not _MISSING:
        if size is None and (cx is _MISSING or cy is _MISSING):
            raise fail(loc, "cx and cy go together when w and h are not given")
        cx = 0.5 * size[0] if cx is _MISSING else number(cx, loc, "cx")
        cy = 0.5 * size[1] if cy is _MISSING else number(cy, loc, "cy")
        centre = (cx, cy)
    image = frame.get("file_path")
    if image is not None and (not isinstance(image, str) or not image):
        raise fail(loc, "file_path must be a non-empty string")
    model, coeffs, fisheye = _lens(frame, doc, loc)
    return CaptureView(c2w, loc, image if image else f"{i:04d}", image, size, focal, fov,
                       centre, model, coeffs, fisheye)


def transforms_format(doc: dict) -> str:
    """Which of TRANSFORMS_FORMATS a transforms document is: instant-ngp by its own keys,
    nerfstudio by pixel intrinsics or a lens model, else Blender."""
    frames = doc.get("frames") if isinstance(doc.get("frames"), list) else []
    frames = [f for f in frames if isinstance(f, dict)]

    def has(*keys: str) -> bool:
        return any(k in doc for k in keys) or any(k in f for f in frames for k in keys)

    if has(*INSTANT_NGP_KEYS, "sharpness"):
        return INSTANT_NGP
    if has("fl_x", "fl_y", "camera_model"):
        return NERFSTUDIO
    return BLENDER


def read_transforms(path: str | Path, doc: Any = None) -> CaptureFile:
    """Blender / nerfstudio / instant-ngp transforms*.json -> views (per-frame keys override the
    top level); ``doc`` is the parsed JSON when the caller already has it."""
    path = Path(path)
    loc_file = str(path)
    doc = read_json(path) if doc is None else doc
    if not isinstance(doc, dict):
        raise fail(loc_file, f"must hold a JSON object, got {json_kind(doc)}")
    views = [_transforms_view(i, loc, frame, doc)
             for i, loc, frame in _frame_objects(doc, "frames", "transform_matrix", loc_file)]
    splits = None
    for s in ("train", "val", "test"):
        key = f"{s}_filenames"
        if key in doc:
            names = doc[key]
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise fail(loc_file, f"key {key!r} must be a list of file names")
            splits = {**(splits or {}), s: list(names)}
    return CaptureFile(path, transforms_format(doc), views, split_files=splits,
                       frame_keys=tuple(k for k in FRAME_KEYS if k in doc))


# ----------------------------------------------------------------------------- camera_path.json


def read_camera_path(path: str | Path, doc: Any = None) -> CaptureFile:
    """nerfstudio camera_path.json: fov is vertical (degrees) against render_height; our
    ``nerdf_intrinsics`` per frame (write_camera_path) for cameras one fov cannot describe."""
    path = Path(path)
    loc_file = str(path)
    doc = read_json(path) if doc is None else doc
    if not isinstance(doc, dict):
        raise fail(loc_file, f"must hold a JSON object, got {json_kind(doc)}")
    kind = doc.get("camera_type", "perspective")
    if not isinstance(kind, str) or kind.lower() != "perspective":
        raise fail(loc_file, f"camera_type {kind!r} is not supported (only 'perspective')")
    for key in ("render_width", "render_height"):
        if key not in doc:
            raise fail(loc_file, f"{key} is missing")
    size = (side(doc["render_width"], loc_file, "render_width"),
            side(doc["render_height"], loc_file, "render_height"))
    declared = doc.get(FRAME_KEY)
    if declared is not None and declared not in ("model", "capture"):
        raise fail(loc_file, f"{FRAME_KEY} must be 'model' or 'capture', got {declared!r:.40}")
    views = []
    for i, loc, frame in _frame_objects(doc, "camera_path", "camera_to_world", loc_file):
        c2w = pose(frame["camera_to_world"], loc, "camera_to_world")
        if "aspect" in frame:
            positive(frame["aspect"], loc, "aspect")  # informational: render_width/height rule
        if "nerdf_intrinsics" in frame:
            intr = frame["nerdf_intrinsics"]
            if not isinstance(intr, dict):
                raise fail(loc, f"nerdf_intrinsics must be an object, got {json_kind(intr)}")
            for key in ("fx", "fy", "cx", "cy"):
                if key not in intr:
                    raise fail(loc, f"nerdf_intrinsics.{key} is missing")
            focal = (positive(intr["fx"], loc, "nerdf_intrinsics.fx"),
                     positive(intr["fy"], loc, "nerdf_intrinsics.fy"))
            centre = (number(intr["cx"], loc, "nerdf_intrinsics.cx"),
                      number(intr["cy"], loc, "nerdf_intrinsics.cy"))
        else:
            if "fov" not in frame:
                raise fail(loc, "fov is missing")
            f = focal_from_fov(math.radians(angle(frame["fov"], loc, "fov", 180.0, "degrees")),
                               size[1])
            focal, centre = (f, f), None
        views.append(CaptureView(c2w, loc, f"{i:04d}", size=size, focal=focal, centre=centre))
    return CaptureFile(path, CAMERA_PATH, views, fps=doc.get("fps"), declared_frame=declared)


# ----------------------------------------------------------------------------- IDR cameras.npz


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 3x4 projection P = K [R | t] (OpenCV axes) -> (K [3, 3] with K[2, 2] = 1 and a positive
    diagonal, camera-to-world [4, 4] with OpenGL axes).

    RQ decomposition of the left 3x3 block by a QR of its row-reversed transpose; the camera
    centre is the null vector of P.
    """
    P = np.asarray(P, np.float64)
    M = P[:, :3]
    if np.linalg.det(M) < 0:  # P is defined up to scale, sign included
        P, M = -P, -M
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    signs = np.diag(np.sign(np.diag(K)))
    K, R = K @ signs, signs @ R
    if np.linalg.det(R) < 0:
        R = -R
        K = -K
    centre = -np.linalg.solve(M, P[:, 3])
    c2w = np.eye(4)
    c2w[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])  # OpenCV (y down, z forward) -> OpenGL
    c2w[:3, 3] = centre
    return K / K[2, 2], c2w


def read_idr(path: str | Path) -> CaptureFile:
    """IDR / NeuS ``cameras.npz`` (``cameras_sphere.npz``) -> views in the world of world_mat_i,
    and ``normalisation`` = inverse(scale_mat_0), which puts the object in the unit sphere.

    Image sizes are not in the file (size None); the principal point is given in pixels.
    """
    path = Path(path)
    loc_file = str(path)
    data = _load_npy(path, loc_file)
    if not hasattr(data, "files"):
        raise fail(loc_file, "must be an .npz archive of world_mat_i / scale_mat_i arrays")
    keys = set(data.files)
    ids = sorted(int(k[len("world_mat_"):]) for k in keys
                 if k.startswith("world_mat_") and k[len("world_mat_"):].isdigit())
    if not ids:
        raise fail(loc_file, "has no world_mat_<i> arrays (an IDR / NeuS cameras.npz)")
    if ids != list(range(len(ids))):
        raise fail(loc_file, f"world_mat indices must run 0..{len(ids) - 1}, got {ids[:8]}")

    def matrix4(key: str) -> np.ndarray:
        m = np.asarray(data[key])
        if m.dtype.kind not in "fiu" or m.shape not in ((4, 4), (3, 4)):
            raise fail(loc_file, f"{key} must be a 4x4 (or 3x4) numeric matrix, got shape "
                                 f"{m.shape}")
        if not np.all(np.isfinite(m)):
            raise fail(loc_file, f"{key} has non-finite numbers")
        return np.vstack([m, [0, 0, 0, 1]]) if m.shape == (3, 4) else m.astype(np.float64)

    views, scale_mats = [], []
    for i in ids:
        loc = f"{loc_file}: frame {i}"
        P = matrix4(f"world_mat_{i}")[:3]
        if abs(np.linalg.det(P[:, :3])) < 1e-12:
            raise fail(loc, f"world_mat_{i} is singular (not a camera projection)")
        K, c2w = decompose_projection(P)
        if abs(K[0, 1]) > MAX_SKEW * K[0, 0]:
            raise fail(loc, f"world_mat_{i} has pixel skew {K[0, 1]:.4g} (fx {K[0, 0]:.4g}); "
                            f"nerdf models cameras without skew")
        check_pose(c2w, loc, f"world_mat_{i}")
        views.append(CaptureView(c2w, loc, f"{i:03d}", focal=(float(K[0, 0]), float(K[1, 1])),
                                 centre=(float(K[0, 2]), float(K[1, 2]))))
        if f"scale_mat_{i}" in keys:
            scale_mats.append(matrix4(f"scale_mat_{i}"))
    normalisation = None
    if scale_mats:
        if len(scale_mats) != len(ids):
            raise fail(loc_file, "scale_mat_<i> must be given for every view or none")
        if any(np.max(np.abs(s - scale_mats[0])) > 1e-6 * np.max(np.abs(scale_mats[0]))
               for s in scale_mats[1:]):
            raise fail(loc_file, "scale_mat_<i> differ between views (one object sphere per "
                                 "capture)")
        s = scale_mats[0]
        if np.max(np.abs(s[3] - [0, 0, 0, 1])) > 1e-6 or s[0, 0] <= 0:
            raise fail(loc_file, "scale_mat_0 must be a scale and translation (bottom row 0 0 0 1)")
        normalisation = np.linalg.inv(s)
    return CaptureFile(path, IDR, views, normalisation=normalisation)


IDR_IMAGE_DIRS = ("image", "images", "rgb")  # where IDR / NeuS captures keep their photos
PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff")


def idr_photos(folder: Path) -> list[Path]:
    """The photos of an IDR / NeuS capture in ``folder`` (its image/, images/ or rgb/ folder,
    sorted by name; cameras.npz does not name them). Raises PoseError naming the folder."""
    for name in IDR_IMAGE_DIRS:
        sub = Path(folder) / name
        if sub.is_dir():
            files = sorted(p for p in sub.iterdir() if p.is_file() and not p.name.startswith(".")
                           and p.suffix.lower() in PHOTO_EXTENSIONS)
            if files:
                return files
    raise fail(str(folder), f"no image folder for the IDR cameras (looked for "
                            f"{', '.join(d + '/' for d in IDR_IMAGE_DIRS)})")


# ----------------------------------------------------------------------------- by content


def read_json(path: Path) -> Any:
    """Parse a JSON file; PoseError naming the file for unreadable, non-UTF-8 or malformed text."""
    loc_file = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as err:
        raise fail(loc_file, f"cannot read ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise fail(loc_file, f"not UTF-8 text ({err.reason} at byte {err.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise fail(loc_file, f"malformed JSON: {err.msg} at line {err.lineno} column "
                             f"{err.colno}") from None
    except RecursionError:
        raise fail(loc_file, "malformed JSON: nested too deeply") from None


def binary_kind(path: Path) -> str | None:
    """LLFF or IDR when the file starts with the .npy / .npz magic, else None (a text file)."""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(len(NPY_MAGIC))
    except OSError as err:
        raise fail(str(path), f"cannot read ({err.strerror or err})") from None
    if magic == NPY_MAGIC:
        return LLFF
    if magic.startswith(ZIP_MAGIC):
        return IDR
    return None


__all__ = ["BLENDER", "CAMERA_MODELS", "CAMERA_PATH", "CAPTURE_FORMATS", "CaptureFile",
           "CaptureView", "DISTORTION_KEYS", "FISHEYE_MODELS", "FRAME_KEY", "IDR", "INSTANT_NGP",
           "LLFF", "NERFSTUDIO", "PINHOLE_MODELS", "PoseError", "RADIAL_MODELS",
           "TRANSFORMS_FORMATS", "binary_kind", "decompose_projection", "llff_row",
           "llff_to_opengl", "read_camera_path", "read_idr", "read_json", "read_llff",
           "read_transforms", "transforms_format"]
