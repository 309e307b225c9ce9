"""Pose files -> Camera objects for rendering, torch-free (numpy + json only).

Formats, told apart by content (not by file name):

- ours (docs/camera_json.md): one camera ``{"camera_to_world", "fx"/"fy"/"cx"/"cy" or "fov_y",
  "width", "height"}``, or a path ``{"cameras": [camera, ...]}``; read here;
- the capture formats (LLFF ``poses_bounds.npy``, Blender / nerfstudio / instant-ngp
  ``transforms*.json``, nerfstudio ``camera_path.json``, IDR / NeuS ``cameras.npz``), read by
  ``runtime/capture_files.py``, the same readers the training loader uses; this module turns
  their views into pinhole cameras at a render size. A view with lens distortion or a fisheye
  flag is refused unless ``lens="pinhole"`` (nerdf-render ``--ignore-distortion``) asks for its
  pinhole part: it is never silently dropped.

Pose frames. A model is trained in the frame its dataset loader moved the capture into (LLFF
recentring and rescaling, nerfstudio rescaling; ``x_model = world_from_file @ x_file``) and
carries that similarity as ``scene.world_from_file``. Files in the capture's own formats
(CAPTURE_FORMATS) hold poses in the capture's frame; our camera JSON holds poses in the model's
frame, as does a camera_path.json that write_camera_path marked ``"nerdf_frame": "model"``.
``load_pose_file(..., frame="auto")`` picks the frame from that (see resolve_pose_frame) and
says which it used; ``load_poses`` applies a world_from_file only when it is given one.

Every pose is checked (shape, finite numbers, orthonormal rotation, bottom row 0 0 0 1) and every
failure raises PoseError whose message names the file, the frame and the field, e.g.
``camera_path.json: frame 3: camera_to_world must have 16 numbers ..., got 15``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import capture_files
from .cameras import Camera, CameraError
from .checks import (
    PoseError,
    angle,
    check_area,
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
from .contract import similarity_matrix
from .files import write_text_atomic

BLENDER_DEFAULT_SIZE = 800         # NeRF-synthetic renders when a Blender file gives no w/h

OUR_CAMERA_KEYS = frozenset(
    {"camera_to_world", "fx", "fy", "cx", "cy", "fov_y", "width", "height", "name"})
OUR_PATH_KEYS = frozenset({"cameras", "fps"})
OURS = ("nerdf camera json", "nerdf camera list")
FORMATS = OURS + capture_files.CAPTURE_FORMATS
# Formats whose poses are in the capture's frame (where load_pose_file's "auto" applies the model's
# world_from_file); our camera JSON is in the model's frame.
CAPTURE_FORMATS = capture_files.CAPTURE_FORMATS
POSE_FRAMES = ("auto", "model", "capture")
FRAME_KEY = capture_files.FRAME_KEY  # camera_path.json: which frame write_camera_path wrote
# What the renderer does with a capture camera that is not a pinhole (distortion, fisheye):
# "refuse" (the default: a one-line error naming --ignore-distortion) or "pinhole" (render its
# pinhole part fx, fy, cx, cy, as asked).
LENS_POLICIES = ("refuse", "pinhole")


# --------------------------------------------------------------------------- our schema


def _default(default_camera: dict | Camera | None, where: str = "default_camera"
             ) -> tuple[Camera | None, bool]:
    """Parse a default camera (may lack a pose) -> (camera or None, whether it has a pose)."""
    if default_camera is None:
        return None, False
    if isinstance(default_camera, Camera):
        return default_camera, True
    if not isinstance(default_camera, dict):
        raise fail(where, f"must be a JSON object, got {json_kind(default_camera)}")
    has_pose = "camera_to_world" in default_camera
    obj = default_camera if has_pose else {**default_camera, "camera_to_world": np.eye(4).tolist()}
    return _resolve_ours(obj, None, where, ()), has_pose


def _resolve_ours(obj: Any, default: Camera | None, loc: str, allow_extra: Collection[str],
                  default_has_pose: bool = False) -> Camera:
    """One camera in our schema; missing fields come from ``default`` (see docs/camera_json.md)."""
    if not isinstance(obj, dict):
        raise fail(loc, f"camera must be a JSON object, got {json_kind(obj)}")
    unknown = sorted(set(obj) - OUR_CAMERA_KEYS - set(allow_extra))
    if unknown:
        raise fail(loc, f"unknown field {unknown[0]!r} (expected some of "
                         f"{', '.join(sorted(OUR_CAMERA_KEYS))})")
    name = obj.get("name", "")
    if not isinstance(name, str):
        raise fail(loc, f"name must be a string, got {json_kind(name)}")

    # Size: given, or the default's, or one side given and the other kept in the default's aspect.
    w = side(obj["width"], loc, "width") if "width" in obj else None
    h = side(obj["height"], loc, "height") if "height" in obj else None
    if w is None or h is None:
        if default is None:
            missing = "width" if w is None else "height"
            raise fail(loc, f"{missing} is required (there is no default camera)")
        if w is None and h is None:
            w, h = default.width, default.height
        elif w is None:
            w = max(1, round(h * default.width / default.height))
        else:
            h = max(1, round(w * default.height / default.width))
    check_area(w, h, loc)

    # Intrinsics: explicit, or from fov_y, or the default resized to (w, h). A single given focal
    # keeps the default's pixel aspect (square pixels without a default).
    base = None
    if default is not None:
        base = default if (default.width, default.height) == (w, h) else default.resized(w, h)
    aspect = base.fx / base.fy if base is not None else 1.0
    has_focal = "fx" in obj or "fy" in obj
    if has_focal and "fov_y" in obj:
        raise fail(loc, "give either fx/fy or fov_y, not both")
    if "fov_y" in obj:
        fy = focal_from_fov(math.radians(angle(obj["fov_y"], loc, "fov_y", 180.0, "degrees")), h)
        fx = fy * aspect
    elif has_focal:
        fx = positive(obj["fx"], loc, "fx") if "fx" in obj else None
        fy = positive(obj["fy"], loc, "fy") if "fy" in obj else None
        fx = fy * aspect if fx is None else fx
        fy = fx / aspect if fy is None else fy
    elif base is not None:
        fx, fy = base.fx, base.fy
    else:
        raise fail(loc, "needs fx/fy or fov_y (there is no default camera)")
    cx = number(obj["cx"], loc, "cx") if "cx" in obj else (base.cx if base else 0.5 * w)
    cy = number(obj["cy"], loc, "cy") if "cy" in obj else (base.cy if base else 0.5 * h)

    if "camera_to_world" in obj:
        c2w = pose(obj["camera_to_world"], loc, "camera_to_world")
    elif default is not None and default_has_pose:
        c2w = default.c2w
    else:
        raise fail(loc, "camera_to_world is required")
    return make_camera(c2w, fx, fy, cx, cy, w, h, name, loc)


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
        raise fail(loc, f"unknown field {unknown[0]!r} beside 'cameras'")
    if "fps" in doc:
        positive(doc["fps"], loc, "fps")
    cams = doc["cameras"]
    if not isinstance(cams, list):
        raise fail(loc, f"cameras must be a list, got {json_kind(cams)}")
    if not cams:
        raise fail(loc, "cameras is empty")
    return [_resolve_ours(c, default, f"{loc}: frame {i}", (), has_pose) for i, c in enumerate(cams)]


# --------------------------------------------------------------------------- capture files


def _check_lens(view: capture_files.CaptureView, lens: str) -> None:
    if lens == "refuse" and not view.is_pinhole:
        raise fail(view.where, f"{view.lens()}: nerdf renders pinhole views and this lens is not "
                               f"one; pass --ignore-distortion (lens='pinhole') to render the "
                               f"pinhole part (fx, fy, cx, cy) of these cameras")


def _transforms_size(view: capture_files.CaptureView, default: Camera | None,
                     override: tuple[int | None, int | None]) -> tuple[int, int]:
    """A transforms frame's image size: stated, else the size asked for (for fov intrinsics),
    else the default camera's, else NeRF-synthetic's 800x800."""
    if view.size is not None:
        return view.size
    if view.focal is not None:
        raise fail(view.where, "w and h are required with fl_x/fl_y (focal lengths are in pixels)")
    if override[0] is not None and override[1] is not None:
        return override
    if default is not None:
        return default.width, default.height
    return BLENDER_DEFAULT_SIZE, BLENDER_DEFAULT_SIZE


def _capture_cameras(capture: capture_files.CaptureFile, default: Camera | None,
                     override: tuple[int | None, int | None], lens: str) -> list[Camera]:
    """The pinhole cameras of a capture file's views, in the file's frame."""
    cams = []
    for view in capture.views:
        _check_lens(view, lens)
        if capture.format in capture_files.TRANSFORMS_FORMATS:
            w, h = _transforms_size(view, default, override)
            check_area(w, h, view.where)
            if not view.has_intrinsics:
                if default is None:
                    raise fail(view.where, "no intrinsics: needs fl_x/fl_y or camera_angle_x")
                base = default if (default.width, default.height) == (w, h) else \
                    default.resized(w, h)
                cams.append(make_camera(view.c2w, base.fx, base.fy, base.cx, base.cy, w, h,
                                        view.name, view.where))
                continue
            cams.append(view.camera(w, h))
        else:
            cams.append(view.camera())
    return cams


def _idr_image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an IDR / NeuS capture's photos: cameras.npz does not say; its image/
    folder beside it does."""
    from .images import image_size

    try:
        return image_size(capture_files.idr_photos(path.parent)[0])
    except PoseError as err:
        raise fail(str(path), f"cameras.npz does not give the image size ({err})") from None


def read_capture(path: str | os.PathLike, doc: Any = None) -> capture_files.CaptureFile:
    """The capture file at ``path`` by its content (npy, npz or JSON), with its views sized (IDR
    files take their photos' size). ``doc``: the parsed JSON, when the caller has it."""
    p = Path(path)
    kind = capture_files.binary_kind(p) if doc is None else None
    if kind == capture_files.LLFF:
        return capture_files.read_llff(p)
    if kind == capture_files.IDR:
        capture = capture_files.read_idr(p)
        size = _idr_image_size(p)
        views = [dataclasses.replace(v, size=size) for v in capture.views]
        return dataclasses.replace(capture, views=views)
    doc = capture_files.read_json(p) if doc is None else doc
    try:
        fmt = detect_format(doc)
    except PoseError as err:
        raise fail(str(path), str(err)) from None
    if fmt == capture_files.CAMERA_PATH:
        return capture_files.read_camera_path(p, doc)
    if fmt in capture_files.TRANSFORMS_FORMATS:
        return capture_files.read_transforms(p, doc)
    raise fail(str(path), f"holds {fmt}, not a capture file")


# --------------------------------------------------------------------------- load_poses


def _similarity(world_from_file: Any) -> tuple[float, np.ndarray, np.ndarray]:
    """Split a 4x4 similarity transform (checked by contract.similarity_matrix) into
    (scale, rotation [3,3], translation [3])."""
    m = np.asarray(similarity_matrix(world_from_file, error=PoseError), dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    return scale, m[:3, :3] / scale, m[:3, 3]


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
            raise fail(f"{loc_file}: frame {i}", "world_from_file @ pose overflows")
        check_pose(c2w, f"{loc_file}: frame {i}", "world_from_file @ pose")
        out.append(Camera(c2w, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.name))
    return out


def to_model_frame(cameras: Sequence[Camera], world_from_file: Any, where: str = ""
                   ) -> list[Camera]:
    """Cameras in a capture's frame -> the model's frame (x_model = world_from_file @ x_file);
    rotations stay orthonormal, intrinsics unchanged. Raises PoseError naming ``where``."""
    if world_from_file is None:
        raise fail(where, "world_from_file is required to map poses from the capture's frame")
    return _to_world(list(cameras), world_from_file, where)


def _override_size(width: Any, height: Any) -> tuple[int | None, int | None]:
    w = None if width is None else side(width, "", "width override")
    h = None if height is None else side(height, "", "height override")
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
        side(cw, loc, "width"), side(ch, loc, "height")
        if (cw, ch) == (cam.width, cam.height):
            out.append(cam)
            continue
        try:  # scaling can overflow intrinsics that were finite (fx = 1e308 at width 1)
            r = cam.resized(cw, ch)
        except CameraError as err:
            raise fail(loc, f"at the size {cw}x{ch} asked for: {err}") from None
        out.append(make_camera(r.c2w, r.fx, r.fy, r.cx, r.cy, cw, ch, cam.name, loc))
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


def detect_format(doc: Any) -> str:
    """Which of FORMATS a parsed JSON document is; raises PoseError (without a file name) if none."""
    if not isinstance(doc, dict):
        raise PoseError(f"a pose file must hold a JSON object, got {json_kind(doc)}")
    if "camera_path" in doc:
        return "nerfstudio camera_path"
    if "frames" in doc:
        return capture_files.transforms_format(doc)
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
                    size: tuple[int | None, int | None], lens: str = "refuse"
                    ) -> tuple[str, list[Camera], str | None, Any]:
    """(format, cameras in the file's own frame, the frame the file declares or None, the frame
    rate it declares or None: a camera_path's or a camera list's top-level ``fps``)."""
    if lens not in LENS_POLICIES:
        raise PoseError(f"lens must be one of {', '.join(LENS_POLICIES)}, got {lens!r:.40}")
    p = Path(path)
    loc_file = str(path)
    doc = None
    if capture_files.binary_kind(p) is None:
        doc = capture_files.read_json(p)
        try:
            fmt = detect_format(doc)
        except PoseError as err:
            raise fail(loc_file, str(err)) from None
        if fmt in OURS:
            fps = doc.get("fps") if fmt == "nerdf camera list" else None
            return fmt, _parse_ours(doc, loc_file, default, has_pose), None, fps
    capture = read_capture(p, doc)
    return (capture.format, _capture_cameras(capture, default, size, lens),
            capture.declared_frame, capture.fps)


def load_poses(path: str | os.PathLike, default_camera: dict | Camera | None = None,
               width: int | None = None, height: int | None = None,
               world_from_file: Any = None, lens: str = "refuse") -> list[Camera]:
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
        lens: "refuse" a capture camera with distortion or a fisheye lens, or render its
            "pinhole" part (LENS_POLICIES).
    Returns:
        list of Camera (c2w OpenGL camera-to-world), at least one.
    Raises:
        PoseError naming the file, the frame index and the field.
    """
    size = _override_size(width, height)
    default, has_pose = _default(default_camera)
    _, cams, _, _ = _read_pose_file(path, default, has_pose, size, lens)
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
        raise fail(where, f"pose frame must be one of {', '.join(POSE_FRAMES)}, got "
                           f"{requested!r:.40}")
    if requested == "auto":
        if declared is not None:
            requested = declared
        else:
            capture = fmt in CAPTURE_FORMATS and world_from_file is not None
            return "capture" if capture else "model"
    if requested == "capture" and world_from_file is None:
        raise fail(where, "poses in the capture's frame need the model's scene.world_from_file, "
                           "which this model does not carry (exported before it was recorded, "
                           "or not trained on a capture); give poses in the model's frame "
                           "(pose frame 'model')")
    return requested


def load_pose_file(path: str | os.PathLike, *, frame: str = "auto", world_from_file: Any = None,
                   default_camera: dict | Camera | None = None, width: int | None = None,
                   height: int | None = None, lens: str = "refuse") -> PoseFile:
    """Read a pose file and bring its poses into the model's frame.

    Args:
        frame: "auto" | "model" | "capture" (see resolve_pose_frame).
        world_from_file: the model's ``scene.world_from_file`` (x_model = M @ x_file) or None.
        default_camera, width, height, lens: as for load_poses.
    Returns:
        PoseFile(cameras in the model's frame, format, frame used).
    Raises:
        PoseError naming the file (and frame index and field).
    """
    size = _override_size(width, height)
    default, has_pose = _default(default_camera)
    fmt, cams, declared, fps = _read_pose_file(path, default, has_pose, size, lens)
    used = resolve_pose_frame(frame, fmt, world_from_file, declared, str(path))
    cams = _to_world(cams, world_from_file if used == "capture" else None, str(path))
    return PoseFile(_resize(cams, size, str(path)), fmt, used, fps)


# --------------------------------------------------------------------------- file facts


# Formats whose image sizes are those of the capture's photos (LLFF hwf, a transforms.json's w/h),
# not a render request (our camera JSON's width/height, a camera_path's render_width/height):
# nerdf-render renders them at the model's training size unless told otherwise (at_size).
CAPTURE_SIZED_FORMATS = (capture_files.BLENDER, capture_files.NERFSTUDIO, capture_files.INSTANT_NGP,
                         capture_files.LLFF, capture_files.IDR)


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
    fps = positive(fps, str(path), "fps")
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
