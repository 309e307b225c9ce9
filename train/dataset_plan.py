"""What loading a dataset works out before any pixel is read, and the steps every format's
planner shares.

A planner (``llff_dataset.plan_llff``, ``blender_dataset.plan_blender``,
``nerfstudio_dataset.plan_nerfstudio``, ``idr_dataset.plan_idr``) parses the pose files through
``runtime.capture_files``, reads image headers only, and returns a ``DatasetPlan``: the cameras and
the ``SceneInfo`` in the loaded frame (``datasets`` describes it per format) and where each view's
image and depth map are. ``datasets.load_dataset`` then reads the pixels (``dataset_images``);
``dataset_summary.summary`` stops at the plan.

Shared here: reading scene.json and the options, choosing the splits, building the cameras and the
SceneInfo, the default resolution, and what to do about lens distortion.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from nerdf.runtime import checks
from nerdf.runtime.cameras import Camera, CameraError
from nerdf.runtime.capture_files import CaptureFile, CaptureView
from nerdf.runtime.checks import PoseError
from nerdf.runtime.contract import ContractError, SceneInfo

SPLITS = ("train", "val", "test")
# LLFF's convention, used for every format without its own split: view i is test when
# i % LLFF_HOLDOUT == 0.
LLFF_HOLDOUT = 8
# Bounded captures whose near/far come from depth bounds or camera distances: margins around them.
BOUNDED_NEAR_MARGIN = 0.9
BOUNDED_FAR_MARGIN = 1.1
BUILTIN_GENERATOR = "nerdf builtin"
# Without a factor, any dataset whose loaded long side would exceed MAX_DEFAULT_SIDE is
# area-averaged by the smallest whole factor that brings it under (LLFF first applies its own
# default, llff_dataset.LLFF_DEFAULT_FACTOR); the planner's note says so in one line.
MAX_DEFAULT_SIDE = 1600


class DatasetError(ValueError):
    """A dataset on disk is malformed; the message names the file (and the field, key or frame)."""


@dataclass
class DatasetPlan:
    """Everything but the pixels: what ``summary`` reports and ``load_dataset`` then reads."""

    format: str
    root: Path
    cameras: list[Camera]
    image_paths: list[Path]
    split: dict[str, list[int]]
    scene: SceneInfo
    world_from_file: np.ndarray
    scale: float
    source_size: tuple[int, int]  # (height, width) of the files on disk
    load_factor: int              # area-downsampling factor applied while reading
    depth_refs: list | None       # per view: Path (npy) or (Path, index) into a stacked npy
    info: dict[str, Any]
    lenses: list | None = None    # per view: (undistort.Lens, zoom) to undo on read, or None


# ----------------------------------------------------------------------------------------------
# Reading the pose files and options


def read_json(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: cannot read ({err})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: malformed JSON at line {err.lineno} column {err.colno} "
                           f"({err.msg})") from None


def finite_number(value: Any, where: str) -> float:
    """A finite float from a JSON value; ``where`` names the file and key for the error."""
    return checks.number(value, "", where, error=DatasetError)


def whole_option(value: Any, name: str, minimum: int = 1) -> int | None:
    """An optional integer option >= minimum (None passes through)."""
    return None if value is None else checks.whole(value, "", name, minimum, DatasetError)


def read_capture(read: Callable[[Path], CaptureFile], path: Path) -> CaptureFile:
    """A capture file through its runtime.capture_files reader, failures as DatasetError."""
    try:
        return read(path)
    except PoseError as err:
        raise DatasetError(str(err)) from None


def read_scene_json(root: Path) -> dict | None:
    """The optional scene.json beside the pose files (built-in scenes write one)."""
    path = root / "scene.json"
    if not path.is_file():
        return None
    data = read_json(path)
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: must hold a JSON object")
    for key in ("near", "far"):
        if key in data:
            finite_number(data[key], f"{path}: key {key!r}")
    if "background" in data:
        bg = data["background"]
        if (not isinstance(bg, list) or len(bg) != 3
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in bg)):
            raise DatasetError(f"{path}: key 'background' must be a list of 3 numbers")
    if "kind" in data and data["kind"] not in ("ndc", "bounded"):
        raise DatasetError(f"{path}: key 'kind' must be 'ndc' or 'bounded', got {data['kind']!r}")
    return data


def builtin_info(meta: dict | None) -> dict[str, Any]:
    meta = meta or {}
    return {"builtin": meta.get("generator") == BUILTIN_GENERATOR,
            "generator": meta.get("generator"), "rig": meta.get("rig"), "scene_json": meta or None}


# ----------------------------------------------------------------------------------------------
# Splits, cameras and the scene


def select_views(split: dict[str, list[int]], splits: Sequence[str] | None,
                 max_views: int | None) -> tuple[list[int], dict[str, list[int]]]:
    """Apply the ``splits`` / ``max_views`` options.

    Args:
        split: split name -> view indices in the file's order.
    Returns:
        (kept file indices in order, split name -> indices into the kept list).
    """
    max_views = whole_option(max_views, "max_views")
    if isinstance(splits, str):
        splits = [splits]
    wanted = list(split) if splits is None else list(splits)
    unknown = [s for s in wanted if s not in SPLITS]
    if unknown:
        raise DatasetError(f"unknown split(s) {unknown}; choose from {list(SPLITS)}")
    chosen = {s: sorted(split[s])[:max_views] for s in SPLITS if s in split and s in wanted}
    keep = sorted({i for idx in chosen.values() for i in idx})
    position = {file_index: k for k, file_index in enumerate(keep)}
    return keep, {s: [position[i] for i in idx] for s, idx in chosen.items()}


def holdout_split(n: int, holdout: int) -> dict[str, list[int]]:
    """Every ``holdout``-th view (i % holdout == 0) is test, the rest train (LLFF convention)."""
    holdout = whole_option(holdout, "holdout", minimum=2)
    test = [i for i in range(n) if i % holdout == 0]
    train = [i for i in range(n) if i % holdout != 0]
    return {"train": train, "test": test}


def dataset_camera(c2w: np.ndarray, focal: tuple[float, float], centre: tuple[float, float],
                   size: tuple[int, int], name: str, where: str) -> Camera:
    """A Camera, turning CameraError into a DatasetError that names the file and frame."""
    try:
        return Camera(c2w, focal[0], focal[1], centre[0], centre[1], size[1], size[0], name)
    except CameraError as err:
        raise DatasetError(f"{where}: {err}") from None


def scaled_cameras(c2w: list[np.ndarray], intr: list[tuple], size: tuple[int, int],
                   load_factor: int, names: list[str], wheres: list[str]) -> list[Camera]:
    h, w = size[0] // load_factor, size[1] // load_factor
    f = float(load_factor)
    return [dataset_camera(m, (k[0] / f, k[1] / f), (k[2] / f, k[3] / f), (h, w), name, where)
            for m, k, name, where in zip(c2w, intr, names, wheres)]


def scene_info(kind: str, near: float, far: float, background: np.ndarray, cameras: list[Camera],
               split: dict[str, list[int]], pos_scale: float, where: Path,
               world_from_file: np.ndarray) -> SceneInfo:
    """The SceneInfo a model trained on these cameras carries, world_from_file included (so the
    capture's own pose files can be rendered in the model's frame, runtime.poses)."""
    first = split["train"][0] if split.get("train") else 0
    cam = cameras[first]
    ndc = None
    if kind == "ndc":
        ndc = {"width": cam.width, "height": cam.height, "focal": cam.fx, "near": 1.0}
    try:
        return SceneInfo(kind=kind, near=near, far=far, background=[float(c) for c in background],
                         ndc=ndc, pos_scale=pos_scale, default_camera=cam.to_dict(),
                         pose_distribution={}, world_from_file=world_from_file)
    except ContractError as err:
        raise DatasetError(f"{where}: {err}") from None


def to_loaded(world_from_file: np.ndarray, scale: float, c2w: np.ndarray) -> np.ndarray:
    """File-frame poses [..., 4, 4] in the loaded frame: the similarity scales the rotation block
    too, and dividing it back out keeps it orthonormal."""
    out = world_from_file @ c2w
    out[..., :3, :3] /= scale
    return out


# ----------------------------------------------------------------------------------------------
# Resolution and lenses (Blender, nerfstudio and IDR: intrinsics from the pose file)


def cap_factor(size: tuple[int, int]) -> int:
    """The smallest whole factor that brings (height, width)'s long side to MAX_DEFAULT_SIDE."""
    return max(1, math.ceil(max(size) / MAX_DEFAULT_SIDE))


def stored_factor(factor: int | None, size: tuple[int, int], root: Path
                  ) -> tuple[int, str | None]:
    """Blender / nerfstudio / IDR load factor: the one given, else 1 unless the files' (height,
    width) exceed MAX_DEFAULT_SIDE on the long side; plus the note to log when that cap applied."""
    if factor is not None:
        return factor, None
    cap = cap_factor(size)
    if cap == 1:
        return 1, None
    return cap, (f"{root}: loading at {size[1] // cap}x{size[0] // cap} (the images are "
                 f"{size[1]}x{size[0]}, area-averaged x{cap}), the default cap of "
                 f"{MAX_DEFAULT_SIDE} px on the long side; pass a factor (--factor 1: full "
                 f"resolution) to choose")


def view_intrinsics(view: CaptureView, size: tuple[int, int], missing: str
                    ) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a view at the files' (height, width); the size the file states, if
    any, must be that of the images. ``missing``: the error when the view has no intrinsics."""
    h0, w0 = size
    if view.size is not None and view.size != (w0, h0):
        key = "w" if view.size[0] != w0 else "h"
        raise DatasetError(f"{view.where} key {key!r} is {view.size[0 if key == 'w' else 1]} but "
                           f"the images are {w0}x{h0}")
    if not view.has_intrinsics:
        raise DatasetError(missing)
    return view.intrinsics(w0, h0)


def plan_lenses(views: list[CaptureView], intr: list[tuple], size: tuple[int, int], policy: str
                ) -> tuple[list, list[tuple], list[dict]]:
    """Per view: the undistort.Lens to undo on read (or None), the intrinsics of the image the
    student sees, and what was done (info["lens"]). "ignore": warn once and keep the pinhole part.
    """
    odd = [v for v in views if not v.is_pinhole]
    if not odd:
        return [None] * len(views), intr, []
    if policy == "ignore":
        more = f" (and {len(odd) - 1} more frames)" if len(odd) > 1 else ""
        warnings.warn(f"{odd[0].where} has {odd[0].lens()}{more}; training on the photos as if "
                      f"they were pinhole (--ignore-distortion)", stacklevel=5)
        return [None] * len(views), intr, []
    from nerdf.train.undistort import Lens, UndistortError, fill_zoom

    h0, w0 = size
    lenses, out, report, zooms = [], [], [], {}
    for view, (fx, fy, cx, cy) in zip(views, intr):
        if view.is_pinhole:
            lenses.append(None)
            out.append((fx, fy, cx, cy))
            continue
        lens = Lens(fx, fy, cx, cy, w0, h0, dict(view.distortion), view.fisheye, view.where)
        key = (fx, fy, cx, cy, tuple(sorted(view.distortion.items())), view.fisheye)
        try:
            zoom = zooms[key] if key in zooms else fill_zoom(lens)
        except UndistortError as err:
            raise DatasetError(f"{err} (or --ignore-distortion to train on them as they are)"
                               if "--ignore-distortion" not in str(err) else str(err)) from None
        zooms[key] = zoom
        lenses.append((lens, zoom))
        out.append((fx * zoom, fy * zoom, cx, cy))
        report.append({"view": view.where, "camera_model": view.camera_model,
                       "fisheye": view.fisheye, "coefficients": dict(view.distortion),
                       "zoom": zoom})
    return lenses, out, report
