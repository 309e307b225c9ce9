"""Posed-image datasets: LLFF, Blender (NeRF-synthetic), nerfstudio / instant-ngp, and the built-in
scenes (which are written in the LLFF and Blender layouts).

Everything is numpy + OpenImageIO, so this module works without torch. ``load_dataset`` detects the
format, converts every pose to our convention (camera-to-world, OpenGL axes, see
``nerdf.runtime.cameras``), moves the poses into a normalised *loaded* frame, and returns a
``Dataset`` whose cameras, images, depths and ``SceneInfo`` all live in that frame.

The loaded frame, per format (``world_from_file`` records it: x_loaded = world_from_file @ x_file):

- LLFF: NeRF's recentring. The bounds are scaled so that ``0.75 * min(near bound)`` becomes 1 (so
  the NDC near plane z = -1 sits in front of all content), then the average pose (mean centre,
  normalised mean viewing axis, mean up axis, orthonormalised) is moved to the identity.
  Forward-facing captures (all view axes within 30 degrees of the mean) get kind "ndc", with
  near/far = min/max of the scaled depth bounds (informational) and pos_scale 1; others
  "bounded", with near/far = 0.9 * min and 1.1 * max of the scaled depth bounds (or scene.json's
  near/far, given in file units, times the scale) and pos_scale = far.
- Blender: the file's frame unchanged (identity, scale 1); near/far 2 and 6 unless ``scene.json``
  says otherwise.
- nerfstudio: translated so the camera centroid is the origin and uniformly scaled so the
  farthest camera is at distance 1; no rotation (the file's up axis is kept). Unless ``scene.json``
  or the ``near``/``far`` arguments say otherwise, near = 0.05 and far = 2.0: the content is
  assumed to lie inside the sphere through the farthest camera, and 2 is that sphere's diameter.

Depth maps (built-in scenes only) are z-depth along the camera axis, which is the ray parameter t
of our unnormalised ray directions; a similarity transform multiplies them by ``scale``.

Loading happens in two stages: a *plan* (parse the pose files, read image headers only, build the
cameras and the scene) and the pixel read. ``summary`` stops after the plan, so it is fast even
for large datasets.
"""

from __future__ import annotations

import json
import math
import re
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from nerdf.runtime import capture_files, checks
from nerdf.runtime.cameras import Camera, CameraError
from nerdf.runtime.capture_files import CaptureFile, CaptureView
from nerdf.runtime.contract import ContractError, SceneInfo
from nerdf.runtime.checks import PoseError
# The capture files are read in one place, torch-free: runtime.capture_files, the readers
# nerdf-render uses on the same files. average_pose is re-exported for callers of this module.
from nerdf.runtime.poses import average_pose

FORMATS = ("llff", "blender", "nerfstudio", "idr")
# What the loader does with photos taken through a lens with distortion or a fisheye:
# "undistort" them to pinhole images (train/undistort.py, the default) or "ignore" the lens and
# train on them as if they were pinhole (a warning says so).
DISTORTION_POLICIES = ("undistort", "ignore")
SPLITS = ("train", "val", "test")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff")

# NeRF's LLFF constants: bounds are scaled so that BD_FACTOR * min(near) = 1, and views whose axes
# stay within FORWARD_FACING_DEG of the mean axis are treated as forward-facing (NDC).
BD_FACTOR = 0.75
FORWARD_FACING_DEG = 30.0
LLFF_HOLDOUT = 8
# Bounded LLFF captures: margins around the scaled depth bounds.
BOUNDED_NEAR_MARGIN = 0.9
BOUNDED_FAR_MARGIN = 1.1
BLENDER_NEAR, BLENDER_FAR = 2.0, 6.0
NERFSTUDIO_NEAR, NERFSTUDIO_FAR = 0.05, 2.0
BUILTIN_GENERATOR = "nerdf builtin"
# Resolution defaults when no factor is given. LLFF loads at the field's factor 8 (a 4032x3024
# capture -> 504x378, the resolution the paper and NeRF report) when the capture ships images_8/
# or is larger than MAX_DEFAULT_SIDE; any dataset whose loaded long side would still exceed
# MAX_DEFAULT_SIDE is area-averaged by the smallest whole factor that brings it under. Both say so
# in one line (load_dataset's ``log``).
LLFF_DEFAULT_FACTOR = 8
MAX_DEFAULT_SIDE = 1600


class DatasetError(ValueError):
    """A dataset on disk is malformed; the message names the file (and the field, key or frame)."""


@dataclass
class Dataset:
    """Posed images in the loaded frame.

    Attributes:
        format: "llff" | "blender" | "nerfstudio" (nerfstudio and instant-ngp) | "idr".
        root: the dataset folder.
        cameras: N cameras, c2w in the loaded frame, intrinsics at the loaded resolution.
        images: [N, H, W, 3] float32 in [0, 1], RGBA composited over ``scene.background``.
        split: "train", "test" (and "val" when the dataset has it) -> indices into cameras/images.
        scene: the SceneInfo the model will carry (pose_distribution left empty; its
            world_from_file is the one below).
        depths: [N, H, W] float32 z-depth in loaded units (the ray parameter t), or None when no
            view has a depth map (views without one, when others have it, are NaN).
        world_from_file: [4, 4] similarity, x_loaded = world_from_file @ x_file.
        scale: the uniform scale inside world_from_file.
        info: extra facts: "builtin" (bool), "generator", "rig", "factor", "image_dir",
            "file_c2w" ([N, 4, 4] OpenGL-axes poses in the file's frame), "view_ids" (index of each
            view in the file), and per format "bounds" ([N, 2] loaded units, LLFF),
            "max_axis_angle_deg" (LLFF), "scene_json" (the parsed scene.json, if any),
            "depth_missing" (indices of views whose depth is NaN), "lens" (per undistorted
            view: its model, coefficients and zoom, see train/undistort.py), "capture_format"
            (capture_files' name of the pose file's format).
        image_paths: the file each image came from.
    """

    format: str
    root: Path
    cameras: list[Camera]
    images: np.ndarray
    split: dict[str, list[int]]
    scene: SceneInfo
    depths: np.ndarray | None
    world_from_file: np.ndarray
    scale: float
    info: dict[str, Any] = field(default_factory=dict)
    image_paths: list[Path] = field(default_factory=list)

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    def subset(self, split_name: str) -> tuple[list[Camera], np.ndarray]:
        """Cameras and images [n, H, W, 3] of one split ("train", "val" or "test")."""
        if split_name not in self.split:
            raise KeyError(f"{self.root}: no split {split_name!r} (has {sorted(self.split)})")
        idx = self.split[split_name]
        return [self.cameras[i] for i in idx], self.images[idx]

    def file_to_loaded(self, c2w_file: np.ndarray) -> np.ndarray:
        """A file-frame camera pose [..., 4, 4] (OpenGL axes) expressed in the loaded frame.

        The similarity scales the rotation block too; dividing it back out keeps it orthonormal.
        """
        return _to_loaded(self.world_from_file, self.scale, np.asarray(c2w_file, np.float64))


# ----------------------------------------------------------------------------------------------
# Small helpers: files, JSON, images


@dataclass
class _Plan:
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


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: cannot read ({err})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: malformed JSON at line {err.lineno} column {err.colno} "
                           f"({err.msg})") from None


def _read_npy(path: Path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except (OSError, ValueError, EOFError) as err:
        raise DatasetError(f"{path}: not a readable .npy array ({err})") from None


def _number(value: Any, where: str) -> float:
    """A finite float from a JSON value; ``where`` names the file and key for the error."""
    return checks.number(value, "", where, error=DatasetError)


def _read_capture(read: Callable[[Path], CaptureFile], path: Path) -> CaptureFile:
    """A capture file through its runtime.capture_files reader, failures as DatasetError."""
    try:
        return read(path)
    except PoseError as err:
        raise DatasetError(str(err)) from None


def _image_header(path: Path) -> tuple[int, int, int]:
    """(height, width, channels) of an image file without decoding its pixels."""
    from nerdf.runtime.images import ImageError, image_header

    try:
        w, h, c = image_header(path)
    except ImageError as err:
        raise DatasetError(str(err)) from None
    return h, w, c


def _read_image(path: Path, background: np.ndarray, size: tuple[int, int],
                factor: int) -> np.ndarray:
    """Decode an image to [H / factor, W / factor, 3] float32 in [0, 1].

    Alpha is read unassociated (as PNG stores it) and composited as rgb * a + bg * (1 - a), which
    is what NeRF's loaders do with the raw file values; then factor x factor blocks are averaged.
    8- and 16-bit files are decoded natively and converted by numpy (much faster than asking
    OpenImageIO for float), and opaque images are averaged before the conversion.

    Args:
        size: the (height, width) the file must have (from the plan's header pass).
    """
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise DatasetError(f"{path}: cannot open image ({oiio.geterror().strip()})")
    try:
        spec = inp.spec()
        nch = spec.nchannels
        native = {oiio.UINT8: ("uint8", 255.0), oiio.UINT16: ("uint16", 65535.0)}
        fmt, peak = native.get(spec.format.basetype, ("float", 1.0))
        pixels = inp.read_image(0, 0, 0, nch, fmt)
        if pixels is None:
            raise DatasetError(f"{path}: cannot decode image ({inp.geterror().strip()})")
    finally:
        inp.close()
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if pixels.shape[:2] != tuple(size):
        raise DatasetError(f"{path}: image is {pixels.shape[1]}x{pixels.shape[0]}, expected "
                           f"{size[1]}x{size[0]}")
    if nch in (1, 3):
        out = _area_downsample(pixels, factor) * np.float32(1 / peak)
    else:  # grey + alpha, RGBA (extra channels beyond the fourth are ignored)
        colour, a = (pixels[..., :1], pixels[..., 1:2]) if nch == 2 else (pixels[..., :3],
                                                                           pixels[..., 3:4])
        alpha = np.clip(a * np.float32(1 / peak), 0.0, 1.0)
        colour = np.broadcast_to(colour, (*colour.shape[:2], 3)) * np.float32(1 / peak)
        out = _area_downsample(colour * alpha + background.astype(np.float32) * (1.0 - alpha),
                               factor)
    if out.shape[-1] == 1:
        out = np.repeat(out, 3, axis=-1)
    return np.clip(out, 0.0, 1.0)


def _area_downsample(arr: np.ndarray, factor: int) -> np.ndarray:
    """Average factor x factor blocks of [H, W, ...] into float32; a bottom/right remainder is
    cropped. Rows are summed first (contiguous memory), then columns, which is several times
    faster than one reduction over both block axes."""
    if factor == 1:
        return arr.astype(np.float32, copy=False)
    h, w = arr.shape[0] // factor, arr.shape[1] // factor
    rest = arr.shape[2:]
    rows = arr[:h * factor, :w * factor].reshape(h, factor, w * factor, *rest)
    rows = rows.sum(axis=1, dtype=np.float32)
    return rows.reshape(h, w, factor, *rest).sum(axis=2) * np.float32(1.0 / factor ** 2)


def _list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and not p.name.startswith(".")
                  and p.suffix.lower() in IMAGE_EXTENSIONS)


def _whole(value: Any, name: str, minimum: int = 1) -> int | None:
    """An optional integer option >= minimum (None passes through)."""
    return None if value is None else checks.whole(value, "", name, minimum, DatasetError)


def _check_background(background: Any) -> np.ndarray | None:
    if background is None:
        return None
    bg = np.asarray(background, dtype=np.float64).reshape(-1)
    if bg.shape != (3,) or not np.all(np.isfinite(bg)):
        raise DatasetError(f"background must be 3 finite numbers, got {background!r}")
    return bg


def _scene_json(root: Path) -> dict | None:
    """The optional scene.json beside the pose files (built-in scenes write one)."""
    path = root / "scene.json"
    if not path.is_file():
        return None
    data = _read_json(path)
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: must hold a JSON object")
    for key in ("near", "far"):
        if key in data:
            _number(data[key], f"{path}: key {key!r}")
    if "background" in data:
        bg = data["background"]
        if (not isinstance(bg, list) or len(bg) != 3
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in bg)):
            raise DatasetError(f"{path}: key 'background' must be a list of 3 numbers")
    if "kind" in data and data["kind"] not in ("ndc", "bounded"):
        raise DatasetError(f"{path}: key 'kind' must be 'ndc' or 'bounded', got {data['kind']!r}")
    return data


def _builtin_info(meta: dict | None) -> dict[str, Any]:
    meta = meta or {}
    return {"builtin": meta.get("generator") == BUILTIN_GENERATOR,
            "generator": meta.get("generator"), "rig": meta.get("rig"), "scene_json": meta or None}


def _camera(c2w: np.ndarray, focal: tuple[float, float], centre: tuple[float, float],
            size: tuple[int, int], name: str, where: str) -> Camera:
    """A Camera, turning CameraError into a DatasetError that names the file and frame."""
    try:
        return Camera(c2w, focal[0], focal[1], centre[0], centre[1], size[1], size[0], name)
    except CameraError as err:
        raise DatasetError(f"{where}: {err}") from None


def _select(split: dict[str, list[int]], splits: Sequence[str] | None,
            max_views: int | None) -> tuple[list[int], dict[str, list[int]]]:
    """Apply the ``splits`` / ``max_views`` options.

    Args:
        split: split name -> view indices in the file's order.
    Returns:
        (kept file indices in order, split name -> indices into the kept list).
    """
    max_views = _whole(max_views, "max_views")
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


def _holdout_split(n: int, holdout: int) -> dict[str, list[int]]:
    """Every ``holdout``-th view (i % holdout == 0) is test, the rest train (LLFF convention)."""
    holdout = _whole(holdout, "holdout", minimum=2)
    test = [i for i in range(n) if i % holdout == 0]
    train = [i for i in range(n) if i % holdout != 0]
    return {"train": train, "test": test}


def _scene(kind: str, near: float, far: float, background: np.ndarray, cameras: list[Camera],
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


def _depth_candidates(root: Path, image: Path, rel: Path | None) -> list[Path]:
    """Per-view depth files we accept, most specific first."""
    out = []
    if rel is not None:
        out.append(root / "depth" / rel.with_suffix(".npy"))
    out.append(root / "depth" / f"{image.stem}.npy")
    return out


def _find_depths(root: Path, images: list[Path], rels: list[Path | None],
                 stacked: list[tuple[Path, list[int]]]) -> list | None:
    """Depth sources for each view, or None when the dataset has no depth.

    Args:
        stacked: (npy path, view indices it covers in order) candidates for [n, H, W] stacks.
    Returns:
        per view, a Path (one npy per view) or (Path, index) into a stacked npy.
    """
    refs: list = [None] * len(images)
    for path, views in stacked:
        if path.is_file():
            for k, v in enumerate(views):
                refs[v] = (path, k)
    for v, (image, rel) in enumerate(zip(images, rels)):
        if refs[v] is None:
            refs[v] = next((p for p in _depth_candidates(root, image, rel) if p.is_file()), None)
    if all(r is None for r in refs):
        return None
    # Views without a file stay None (their depth is NaN); _plan warns about those it keeps.
    return refs


def _check_stacked_depth(path: Path, n: int, size: tuple[int, int]) -> None:
    if not path.is_file():
        return
    arr = _read_npy(path, mmap=True)
    if arr.shape != (n, *size):
        raise DatasetError(f"{path}: depth must have shape {(n, *size)} (views, height, width), "
                           f"got {arr.shape}")


# ----------------------------------------------------------------------------------------------
# LLFF


def _llff_folder(root: Path, hwf: np.ndarray, factor: int | None, pb: Path
                 ) -> tuple[Path, float, int, tuple[int, int]]:
    """Choose the image folder for LLFF.

    Returns:
        (folder, ratio of full resolution to the files' resolution, extra load-time factor,
         (height, width) of the files).
    """
    full_h, full_w = float(hwf[0]), float(hwf[1])
    numbered = {}
    for p in root.iterdir():
        m = re.fullmatch(r"images_(\d+)", p.name)
        if p.is_dir() and m and int(m.group(1)) >= 1:
            numbered[int(m.group(1))] = p
    plain = root / "images"
    has_plain = plain.is_dir()
    divisors = [k for k in numbered if factor is not None and factor % k == 0]
    if divisors:
        nominal = max(divisors)  # images_<factor>, or a finer images_N downsampled on load
        folder = numbered[nominal]
    elif has_plain:
        folder, nominal = plain, None
    elif factor is None and numbered:
        nominal = min(numbered)  # the highest resolution on disk
        folder = numbered[nominal]
    else:
        have = sorted(p.name for p in [*numbered.values(), *([plain] if has_plain else [])])
        want = f"images_{factor}/ or images/" if factor else "images/ or images_<N>/"
        raise DatasetError(f"{root}: no image folder for {pb.name} (wanted {want}, found "
                           f"{have or 'none'})")
    files = _list_images(folder)
    if not files:
        raise DatasetError(f"{folder}: no images (looked for {', '.join(IMAGE_EXTENSIONS)})")
    h, w, _ = _image_header(files[0])
    if nominal is not None:
        # images_N: the files must be the full-resolution hwf divided by N (rounded either way).
        if abs(h - full_h / nominal) >= 1 or abs(w - full_w / nominal) >= 1:
            raise DatasetError(
                f"{files[0]}: image is {w}x{h} but {pb.name} hwf ({full_w:g}x{full_h:g}) / "
                f"{nominal} = {full_w / nominal:g}x{full_h / nominal:g}")
        ratio = float(nominal)
    else:
        ratio = full_w / w
        if abs(full_h / ratio - h) >= 1:
            raise DatasetError(
                f"{files[0]}: image is {w}x{h}, not the aspect ratio of {pb.name} hwf "
                f"({full_w:g}x{full_h:g})")
    load_factor = 1
    if factor is not None and nominal != factor:
        # Downsample images/ on load so that the total factor relative to hwf is `factor`.
        extra = factor / ratio
        if abs(extra - round(extra)) > 1e-3 or round(extra) < 1:
            raise DatasetError(
                f"{folder}: images are at 1/{ratio:g} of {pb.name}'s resolution; factor {factor} "
                f"is not a whole multiple of that")
        load_factor = int(round(extra))
    return folder, ratio, load_factor, (h, w)


def _cap_factor(size: tuple[int, int]) -> int:
    """The smallest whole factor that brings (height, width)'s long side to MAX_DEFAULT_SIDE."""
    return max(1, math.ceil(max(size) / MAX_DEFAULT_SIDE))


def _llff_default(root: Path, hwf: np.ndarray, pb: Path
                  ) -> tuple[Path, float, int, tuple[int, int], str | None]:
    """_llff_folder without a factor: the resolution defaults (LLFF_DEFAULT_FACTOR, then the
    MAX_DEFAULT_SIDE cap), plus the one-line note to log when they downscaled (else None)."""
    as_stored = _llff_folder(root, hwf, None, pb)  # images/ or the finest images_N, as stored
    folder, ratio, load_factor, (h0, w0) = as_stored
    why = None
    has_8 = (root / f"images_{LLFF_DEFAULT_FACTOR}").is_dir()
    if has_8 or max(float(hwf[0]), float(hwf[1])) > MAX_DEFAULT_SIDE:
        try:
            folder, ratio, load_factor, (h0, w0) = _llff_folder(root, hwf, LLFF_DEFAULT_FACTOR, pb)
            why = f"the field's LLFF factor {LLFF_DEFAULT_FACTOR}"
        except DatasetError:
            pass  # no folder reaches factor 8 (e.g. images/ at 1/3): the size cap below decides
    cap = _cap_factor((h0 // load_factor, w0 // load_factor))
    if cap > 1:
        load_factor *= cap
        why = f"the default cap of {MAX_DEFAULT_SIDE} px on the long side"
    if ratio * load_factor == as_stored[1]:
        return folder, ratio, load_factor, (h0, w0), None  # what is on disk: nothing to say
    h, w = h0 // load_factor, w0 // load_factor
    src = f"{folder.name}/" + (f" area-averaged x{load_factor}" if load_factor > 1 else "")
    note = (f"{root}: loading at {w}x{h} ({src}; 1/{ratio * load_factor:g} of the capture's "
            f"{float(hwf[1]):g}x{float(hwf[0]):g}), {why}; pass a factor (--factor 1: full "
            f"resolution) to choose")
    return folder, ratio, load_factor, (h0, w0), note


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _axis_angles_deg(c2w: np.ndarray) -> np.ndarray:
    """Angle [N] of each view's axis from the normalised mean axis, in degrees."""
    axes = c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    mean = axes.sum(0)
    if np.linalg.norm(mean) < 1e-9:
        return np.full(len(axes), 180.0)
    cos = np.clip(axes @ _normalize(mean), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def _plan_llff(root: Path, *, factor, background, max_views, splits, holdout, kind, near, far,
               **_) -> _Plan:
    pb = root / "poses_bounds.npy"
    capture = _read_capture(capture_files.read_llff, pb)
    n = len(capture.views)
    bounds = capture.bounds
    view0 = capture.views[0]
    hwf = np.array([view0.size[1], view0.size[0], view0.focal[0]], np.float64)
    for k, view in enumerate(capture.views[1:], start=1):
        other = np.array([view.size[1], view.size[0], view.focal[0]])
        if np.any(np.abs(other - hwf) > 1e-3 * hwf):
            raise DatasetError(f"{pb}: view {k} hwf {other.tolist()} differs from view 0 "
                               f"{hwf.tolist()} (one image size per dataset)")
    if np.any(bounds <= 0):
        raise DatasetError(f"{pb}: depth bounds (last two columns) must be positive")

    note = None
    if factor is None:
        folder, ratio, load_factor, (h0, w0), note = _llff_default(root, hwf, pb)
    else:
        folder, ratio, load_factor, (h0, w0) = _llff_folder(root, hwf, factor, pb)
    files = _list_images(folder)
    if len(files) != n:
        raise DatasetError(f"{folder}: {len(files)} images but {pb.name} has {n} poses")
    for f in files[1:]:
        size = _image_header(f)[:2]
        if size != (h0, w0):
            raise DatasetError(f"{f}: image is {size[1]}x{size[0]}, the others {w0}x{h0}")

    # Poses into the loaded frame: scale so BD_FACTOR * min(near) = 1, then recentre.
    file_c2w = np.stack([v.c2w for v in capture.views])
    scale = 1.0 / (float(bounds.min()) * BD_FACTOR)
    scaled = file_c2w.copy()
    scaled[:, :3, 3] *= scale
    try:
        inv_avg = np.linalg.inv(average_pose(scaled))
    except PoseError as err:  # e.g. view axes that cancel out: no average camera to recentre on
        raise DatasetError(f"{pb}: {err}") from None
    world_from_file = inv_avg @ np.diag([scale, scale, scale, 1.0])
    loaded = inv_avg @ scaled
    bounds_loaded = bounds * scale
    angles = _axis_angles_deg(loaded)

    meta = _scene_json(root)
    kind = kind or (meta or {}).get("kind") or (
        "ndc" if angles.max() <= FORWARD_FACING_DEG else "bounded")
    if kind == "ndc":
        # Informational for NDC (rays use the plane z = -1): the scaled depth bounds.
        near_v, far_v, pos_scale = float(bounds_loaded.min()), float(bounds_loaded.max()), 1.0
    elif meta and "near" in meta and "far" in meta:
        # A built-in scene knows its range exactly (in file units, like its poses).
        near_v, far_v, pos_scale = scale * float(meta["near"]), scale * float(meta["far"]), None
    else:
        near_v = BOUNDED_NEAR_MARGIN * float(bounds_loaded.min())
        far_v = BOUNDED_FAR_MARGIN * float(bounds_loaded.max())
        pos_scale = None
    near_v = near if near is not None else near_v
    far_v = far if far is not None else far_v
    if pos_scale is None:
        pos_scale = far_v  # bounded: points within the far range of a camera map to about [-1, 1]
    bg = background if background is not None else np.asarray(
        (meta or {}).get("background", [0.0, 0.0, 0.0]), np.float64)

    keep, split = _select(_holdout_split(n, holdout), splits, max_views)
    total = ratio * load_factor
    h, w = h0 // load_factor, w0 // load_factor
    focal = float(hwf[2]) / total
    cameras = [_camera(loaded[i], (focal, focal), (w / 2.0, h / 2.0), (h, w), files[i].stem,
                       f"{pb} view {i}") for i in keep]
    scene = _scene(kind, near_v, far_v, bg, cameras, split, pos_scale, pb, world_from_file)

    _check_stacked_depth(root / "depth.npy", n, (h0, w0))
    all_refs = _find_depths(root, files, [None] * n, [(root / "depth.npy", list(range(n)))])
    info = {**_builtin_info(meta), "factor": total, "image_dir": folder.name,
            "capture_format": capture.format,
            "file_c2w": file_c2w[keep], "view_ids": keep, "bounds": bounds_loaded[keep],
            "max_axis_angle_deg": float(angles.max()), "default_downscale": note}
    return _Plan("llff", root, cameras, [files[i] for i in keep], split, scene, world_from_file,
                 scale, (h0, w0), load_factor,
                 None if all_refs is None else [all_refs[i] for i in keep], info)


# ----------------------------------------------------------------------------------------------
# Blender, nerfstudio / instant-ngp (JSON transforms) and IDR (cameras.npz): the views come from
# runtime.capture_files; what is checked here is what training adds (images, one size).


def _frame_image(root: Path, file_path: str | None, where: str) -> Path:
    """The image a frame's file_path names; Blender paths may lack the extension."""
    if file_path is None:
        raise DatasetError(f"{where} is missing key 'file_path' (the frame's image)")
    base = (root / file_path)
    tried = [base] if base.suffix.lower() in IMAGE_EXTENSIONS else []
    tried += [base.with_name(base.name + ext) for ext in (".png", ".jpg", ".jpeg", ".exr")]
    for p in tried:
        if p.is_file():
            return p
    raise DatasetError(f"{where} (file_path {file_path!r}): image not found (tried "
                       f"{', '.join(str(p) for p in tried)})")


def _same_size(images: list[Path]) -> tuple[int, int]:
    """(height, width) shared by all images; every header is read to check it."""
    h0, w0, _ = _image_header(images[0])
    for p in images[1:]:
        h, w, _ = _image_header(p)
        if (h, w) != (h0, w0):
            raise DatasetError(f"{p}: image is {w}x{h}, but {images[0].name} is {w0}x{h0} "
                               f"(one image size per dataset)")
    return h0, w0


def _intrinsics(view: CaptureView, size: tuple[int, int], missing: str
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


def _stored_factor(factor: int | None, size: tuple[int, int], root: Path
                   ) -> tuple[int, str | None]:
    """Blender / nerfstudio / IDR load factor: the one given, else 1 unless the files' (height,
    width) exceed MAX_DEFAULT_SIDE on the long side; plus the note to log when that cap applied."""
    if factor is not None:
        return factor, None
    cap = _cap_factor(size)
    if cap == 1:
        return 1, None
    return cap, (f"{root}: loading at {size[1] // cap}x{size[0] // cap} (the images are "
                 f"{size[1]}x{size[0]}, area-averaged x{cap}), the default cap of "
                 f"{MAX_DEFAULT_SIDE} px on the long side; pass a factor (--factor 1: full "
                 f"resolution) to choose")


def _lenses(views: list[CaptureView], intr: list[tuple], size: tuple[int, int], policy: str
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


def _scaled_cameras(c2w: list[np.ndarray], intr: list[tuple], size: tuple[int, int],
                    load_factor: int, names: list[str], wheres: list[str]) -> list[Camera]:
    h, w = size[0] // load_factor, size[1] // load_factor
    f = float(load_factor)
    return [_camera(m, (k[0] / f, k[1] / f), (k[2] / f, k[3] / f), (h, w), name, where)
            for m, k, name, where in zip(c2w, intr, names, wheres)]


def _plan_blender(root: Path, *, factor, background, max_views, splits, near, far,
                  distortion="undistort", **_) -> _Plan:
    split_of, files, rels, views = {}, [], [], []
    for s in SPLITS:
        path = root / f"transforms_{s}.json"
        if not path.is_file():
            continue
        capture = _read_capture(capture_files.read_transforms, path)
        split_of[s] = []
        for view in capture.views:
            img = _frame_image(root, view.image, view.where)
            split_of[s].append(len(files))
            files.append(img)
            rels.append(img.relative_to(root) if img.is_relative_to(root) else None)
            views.append(view)
    n = len(files)
    size = _same_size(files)
    intr = [_intrinsics(v, size, f"{v.where.rsplit(': frame', 1)[0]}: missing key "
                                 f"'camera_angle_x' (or fl_x)") for v in views]
    lenses, intr, lens_report = _lenses(views, intr, size, distortion)

    meta = _scene_json(root)
    near_v = near if near is not None else float((meta or {}).get("near", BLENDER_NEAR))
    far_v = far if far is not None else float((meta or {}).get("far", BLENDER_FAR))
    bg = background if background is not None else np.asarray(
        (meta or {}).get("background", [1.0, 1.0, 1.0]), np.float64)
    load_factor, note = _stored_factor(factor, size, root)
    keep, split = _select(split_of, splits, max_views)
    cameras = _scaled_cameras([views[i].c2w for i in keep], [intr[i] for i in keep], size,
                              load_factor, [files[i].stem for i in keep],
                              [views[i].where for i in keep])
    scene = _scene("bounded", near_v, far_v, bg, cameras, split, far_v, root, np.eye(4))

    stacked = [(root / f"depth_{s}.npy", idx) for s, idx in split_of.items()]
    stacked.append((root / "depth.npy", list(range(n))))
    for s, idx in split_of.items():
        _check_stacked_depth(root / f"depth_{s}.npy", len(idx), size)
    _check_stacked_depth(root / "depth.npy", n, size)
    refs = _find_depths(root, files, rels, stacked)
    info = {**_builtin_info(meta), "factor": load_factor, "image_dir": None,
            "capture_format": capture_files.BLENDER,
            "file_c2w": np.stack([views[i].c2w for i in keep]), "view_ids": keep,
            "default_downscale": note, "lens": lens_report}
    return _Plan("blender", root, cameras, [files[i] for i in keep], split, scene, np.eye(4), 1.0,
                 size, load_factor, None if refs is None else [refs[i] for i in keep], info,
                 [lenses[i] for i in keep])


def _named_split(capture: CaptureFile, files: list[Path], root: Path) -> dict | None:
    """nerfstudio's optional train_filenames / val_filenames / test_filenames lists."""
    if capture.split_files is None:
        return None
    index = {f.resolve(): i for i, f in enumerate(files)}
    split = {}
    for s, names in capture.split_files.items():
        idx = []
        for name in names:
            target = (root / name).resolve()
            if target not in index:
                raise DatasetError(f"{capture.path}: key '{s}_filenames' names {name!r}, which "
                                   f"no frame uses")
            idx.append(index[target])
        split[s] = idx
    return split


def _centre_and_scale(c2w: np.ndarray) -> tuple[np.ndarray, float]:
    """nerfstudio's loaded frame: (world_from_file moving the camera centroid to the origin and
    the farthest camera to distance 1, that scale)."""
    centres = c2w[:, :3, 3]
    centroid = centres.mean(0)
    radius = float(np.linalg.norm(centres - centroid, axis=1).max())
    scale = 1.0 / radius if radius > 1e-9 else 1.0
    world_from_file = np.diag([scale, scale, scale, 1.0])
    world_from_file[:3, 3] = -scale * centroid
    return world_from_file, scale


def _to_loaded(world_from_file: np.ndarray, scale: float, c2w: np.ndarray) -> np.ndarray:
    """File-frame poses [..., 4, 4] in the loaded frame: the similarity scales the rotation block
    too, and dividing it back out keeps it orthonormal."""
    out = world_from_file @ c2w
    out[..., :3, :3] /= scale
    return out


def _plan_nerfstudio(root: Path, *, factor, background, max_views, splits, holdout, near, far,
                     distortion="undistort", **_) -> _Plan:
    path = root / "transforms.json"
    capture = _read_capture(capture_files.read_transforms, path)
    views = capture.views
    files = [_frame_image(root, v.image, v.where) for v in views]
    size = _same_size(files)
    intr = [_intrinsics(v, size, f"{v.where}: no intrinsics (needs fl_x or camera_angle_x at "
                                 f"the top level or in the frame)") for v in views]
    lenses, intr, lens_report = _lenses(views, intr, size, distortion)
    n = len(files)

    file_c2w = np.stack([v.c2w for v in views])
    world_from_file, scale = _centre_and_scale(file_c2w)
    loaded = _to_loaded(world_from_file, scale, file_c2w)

    meta = _scene_json(root)
    near_v = near if near is not None else (
        scale * float(meta["near"]) if meta and "near" in meta else NERFSTUDIO_NEAR)
    far_v = far if far is not None else (
        scale * float(meta["far"]) if meta and "far" in meta else NERFSTUDIO_FAR)
    bg = background if background is not None else np.asarray(
        (meta or {}).get("background", [0.0, 0.0, 0.0]), np.float64)
    split_all = _named_split(capture, files, root) or _holdout_split(n, holdout)
    keep, split = _select(split_all, splits, max_views)
    load_factor, note = _stored_factor(factor, size, root)
    cameras = _scaled_cameras([loaded[i] for i in keep], [intr[i] for i in keep], size,
                              load_factor, [files[i].stem for i in keep],
                              [views[i].where for i in keep])
    scene = _scene("bounded", near_v, far_v, bg, cameras, split, far_v, path, world_from_file)

    rels = [f.relative_to(root) if f.is_relative_to(root) else None for f in files]
    _check_stacked_depth(root / "depth.npy", n, size)
    refs = _find_depths(root, files, rels, [(root / "depth.npy", list(range(n)))])
    info = {**_builtin_info(meta), "factor": load_factor, "image_dir": None,
            "capture_format": capture.format,
            "file_c2w": file_c2w[keep], "view_ids": keep,
            "default_downscale": note, "lens": lens_report,
            "ignored_keys": sorted(capture.frame_keys)}
    return _Plan("nerfstudio", root, cameras, [files[i] for i in keep], split, scene,
                 world_from_file, scale, size, load_factor,
                 None if refs is None else [refs[i] for i in keep], info,
                 [lenses[i] for i in keep])


IDR_CAMERA_FILES = ("cameras_sphere.npz", "cameras.npz")
# IDR / NeuS captures put the object inside the unit sphere (scale_mat); cameras sit outside it.
# near / far: the camera's distance to the sphere's centre -/+ the sphere's radius, with margins.
IDR_SPHERE_RADIUS = 1.0


def _plan_idr(root: Path, *, factor, background, max_views, splits, holdout, near, far,
              **_) -> _Plan:
    path = next(root / f for f in IDR_CAMERA_FILES if (root / f).is_file())
    capture = _read_capture(capture_files.read_idr, path)
    views = capture.views
    files = _read_capture(capture_files.idr_photos, root)
    n = len(views)
    if len(files) != n:
        raise DatasetError(f"{files[0].parent}: {len(files)} images but {path.name} has {n} "
                           f"cameras (world_mat_0..{n - 1})")
    size = _same_size(files)
    intr = [v.intrinsics(size[1], size[0]) for v in views]  # pixels, as the projections say

    file_c2w = np.stack([v.c2w for v in views])
    if capture.normalisation is not None:
        world_from_file = capture.normalisation
        scale = float(np.cbrt(np.linalg.det(world_from_file[:3, :3])))
    else:  # no object sphere given: nerfstudio's normalisation of the cameras
        world_from_file, scale = _centre_and_scale(file_c2w)
    loaded = _to_loaded(world_from_file, scale, file_c2w)
    dist = np.linalg.norm(loaded[:, :3, 3], axis=1)
    near_v = near if near is not None else max(0.05, BOUNDED_NEAR_MARGIN *
                                              float(dist.min() - IDR_SPHERE_RADIUS))
    far_v = far if far is not None else BOUNDED_FAR_MARGIN * float(dist.max() + IDR_SPHERE_RADIUS)
    bg = background if background is not None else np.zeros(3)
    keep, split = _select(_holdout_split(n, holdout), splits, max_views)
    load_factor, note = _stored_factor(factor, size, root)
    cameras = _scaled_cameras([loaded[i] for i in keep], [intr[i] for i in keep], size,
                              load_factor, [files[i].stem for i in keep],
                              [views[i].where for i in keep])
    scene = _scene("bounded", near_v, far_v, bg, cameras, split, far_v, path, world_from_file)
    info = {**_builtin_info(_scene_json(root)), "factor": load_factor, "image_dir": files[0].parent.name,
            "capture_format": capture.format, "file_c2w": file_c2w[keep], "view_ids": keep,
            "default_downscale": note, "lens": []}
    return _Plan("idr", root, cameras, [files[i] for i in keep], split, scene, world_from_file,
                 scale, size, load_factor, None, info)


# ----------------------------------------------------------------------------------------------
# Detection, loading, summary


def detect_format(path: str | Path) -> tuple[str, Path]:
    """(format, dataset folder) of a folder, or of its poses_bounds.npy / transforms*.json."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or folder")
    if p.is_file():
        if p.name == "poses_bounds.npy":
            return "llff", p.parent
        if re.fullmatch(r"transforms_(train|val|test)\.json", p.name):
            return "blender", p.parent
        if p.name == "transforms.json":
            return "nerfstudio", p.parent
        if p.name in IDR_CAMERA_FILES:
            return "idr", p.parent
        raise DatasetError(f"{p}: not a dataset pose file (poses_bounds.npy, transforms.json, "
                           f"transforms_<split>.json, {' or '.join(IDR_CAMERA_FILES)})")
    if (p / "poses_bounds.npy").is_file():
        return "llff", p
    if any((p / f"transforms_{s}.json").is_file() for s in SPLITS):
        return "blender", p
    if (p / "transforms.json").is_file():
        return "nerfstudio", p
    if any((p / f).is_file() for f in IDR_CAMERA_FILES):
        return "idr", p
    raise DatasetError(f"{p}: no dataset found (looked for poses_bounds.npy, "
                       f"transforms_{{train,val,test}}.json, transforms.json and "
                       f"{', '.join(IDR_CAMERA_FILES)})")


_PLANNERS = {"llff": _plan_llff, "blender": _plan_blender, "nerfstudio": _plan_nerfstudio,
             "idr": _plan_idr}


def _stderr_log(msg: str) -> None:
    print(f"nerdf: {msg}", file=sys.stderr, flush=True)


def _plan(path, *, fmt=None, factor=None, background=None, max_views=None, splits=None,
          holdout=LLFF_HOLDOUT, kind=None, near=None, far=None, distortion="undistort",
          log: Callable[[str], None] | None = None) -> _Plan:
    detected, root = detect_format(path)
    if fmt is not None:
        if fmt not in FORMATS:
            raise DatasetError(f"format must be one of {FORMATS}, got {fmt!r}")
        detected = fmt
    if distortion not in DISTORTION_POLICIES:
        raise DatasetError(f"distortion must be one of {DISTORTION_POLICIES}, got {distortion!r}")
    if kind is not None and kind not in ("ndc", "bounded"):
        raise DatasetError(f"kind must be 'ndc' or 'bounded', got {kind!r}")
    if kind == "ndc" and detected != "llff":
        raise DatasetError(f"{root}: kind 'ndc' needs a forward-facing LLFF dataset")
    for name, value in (("near", near), ("far", far)):
        if value is not None:
            _number(value, name)
    plan = _PLANNERS[detected](
        root, factor=_whole(factor, "factor"), background=_check_background(background),
        max_views=max_views, splits=splits, holdout=holdout, kind=kind, near=near, far=far,
        distortion=distortion)
    if not plan.cameras:
        raise DatasetError(f"{root}: no views left after choosing splits {splits!r}")
    if plan.info.get("default_downscale"):
        (log or _stderr_log)(plan.info["default_downscale"])
    missing = [k for k, ref in enumerate(plan.depth_refs or []) if ref is None]
    plan.info["depth_missing"] = missing
    if missing:
        # e.g. the built-in orbit scene's val/ copies have no depth files: keep the other views'
        # depth and mark these NaN rather than refusing the whole dataset.
        first = plan.image_paths[missing[0]]
        warnings.warn(f"{root}: no depth map for {len(missing)} of {len(plan.cameras)} views "
                      f"(first {first}; looked in {root / 'depth'}); their depths are NaN",
                      stacklevel=3)
    return plan


def _read_depth(ref, size: tuple[int, int]) -> np.ndarray:
    if isinstance(ref, tuple):
        path, k = ref
        depth = np.asarray(_read_npy(path, mmap=True)[k], np.float32)
    else:
        path = ref
        depth = _read_npy(path)
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.shape != size:
            raise DatasetError(f"{path}: depth must have shape {size} (the image's height, "
                               f"width), got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating) and not np.issubdtype(depth.dtype, np.integer):
        raise DatasetError(f"{path}: depth must be numeric, got dtype {depth.dtype}")
    return depth.astype(np.float32)


def load_dataset(path: str | Path, *, factor: int | None = None,
                 background: Sequence[float] | None = None, max_views: int | None = None,
                 splits: Sequence[str] | None = None, holdout: int = LLFF_HOLDOUT,
                 kind: str | None = None, near: float | None = None, far: float | None = None,
                 distortion: str = "undistort", fmt: str | None = None,
                 log: Callable[[str], None] | None = None) -> Dataset:
    """Load a posed-image dataset (format detected from the files).

    Args:
        path: the dataset folder, or its poses_bounds.npy / transforms*.json.
        factor: downsampling factor. LLFF: relative to the full resolution in poses_bounds.npy
            (images_<factor>/ when present, else images/ area-averaged on load); Blender and
            nerfstudio: relative to the image files. None: the resolution defaults. LLFF loads
            at LLFF_DEFAULT_FACTOR (8) when the capture has images_8/ or its poses' size exceeds
            MAX_DEFAULT_SIDE (1600 px) on the long side, else as stored (images/ if present, else
            the highest-resolution images_N/); then any dataset still above MAX_DEFAULT_SIDE on
            the long side is area-averaged by the smallest whole factor that brings it under.
            Such a default downscale is reported in one line through ``log`` and recorded in
            ``info["default_downscale"]``.
        background: [3] colour behind RGBA images and the scene (default: scene.json's, else white
            for Blender, black otherwise).
        max_views: keep at most this many views of each split (the first ones, in file order).
            The loaded frame does not depend on it (LLFF and nerfstudio normalise with all views).
        splits: which splits to load (default all present), e.g. ("train",).
        holdout: LLFF / nerfstudio hold-out: view i is test when i % holdout == 0.
        kind: force "ndc" or "bounded" (LLFF only; default: detected from the view axes).
        near, far: override the scene's near/far in loaded units.
        distortion: photos taken through a lens with distortion or a fisheye (nerfstudio /
            instant-ngp camera_model, k1..k4, p1, p2, is_fisheye): "undistort" them into pinhole
            images on read (train/undistort.py; the cameras get the undistorted intrinsics) or
            "ignore" the lens with a warning (nerdf-train --ignore-distortion).
        fmt: force the format ("llff", "blender", "nerfstudio", "idr") instead of detecting it.
        log: receives the one-line note of a default downscale (default: printed on stderr).
    Returns:
        a Dataset; images [N, H, W, 3] float32, depths [N, H, W] float32 or None.
    Raises:
        DatasetError (a ValueError) naming the file and field for any malformed input.
    """
    plan = _plan(path, fmt=fmt, factor=factor, background=background, max_views=max_views,
                 splits=splits, holdout=holdout, kind=kind, near=near, far=far,
                 distortion=distortion, log=log)
    bg = np.asarray(plan.scene.background, np.float32)
    h, w = plan.cameras[0].height, plan.cameras[0].width
    images = np.empty((len(plan.image_paths), h, w, 3), np.float32)
    lenses = plan.lenses or [None] * len(plan.image_paths)
    for k, (p, undo) in enumerate(zip(plan.image_paths, lenses)):
        if undo is None:
            images[k] = _read_image(p, bg, plan.source_size, plan.load_factor)
        else:  # undistort at the photo's resolution, then area-average like any other image
            from nerdf.train.undistort import undistort_image

            full = undistort_image(_read_image(p, bg, plan.source_size, 1), *undo)
            images[k] = _area_downsample(full, plan.load_factor)
    depths = None
    if plan.depth_refs is not None:
        depths = np.empty((len(plan.image_paths), h, w), np.float32)
        for k, ref in enumerate(plan.depth_refs):
            # z-depth scales with the similarity's uniform scale (rotations keep it).
            depths[k] = np.nan if ref is None else _area_downsample(
                _read_depth(ref, plan.source_size), plan.load_factor)
        depths *= np.float32(plan.scale)
    return Dataset(plan.format, plan.root, plan.cameras, images, plan.split, plan.scene, depths,
                   plan.world_from_file, plan.scale, plan.info, plan.image_paths)


def summary(path: str | Path, **kw) -> dict[str, Any]:
    """What a dataset holds, from its pose files and image headers only (no pixels decoded).

    Args:
        path, **kw: as for ``load_dataset``.
    Returns:
        a JSON-ready dict: format, root, builtin, n_views, n_train, n_val, n_test, width, height,
        kind, ndc (bool), ndc_params (dict or None), near, far, pos_scale, focal (fx), background,
        factor, has_depth, scale.
    """
    plan = _plan(path, **kw)
    cam = plan.cameras[0]
    scene = plan.scene
    return {
        "format": plan.format,
        "root": str(plan.root),
        "builtin": bool(plan.info.get("builtin")),
        "n_views": len(plan.cameras),
        "n_train": len(plan.split.get("train", [])),
        "n_val": len(plan.split.get("val", [])),
        "n_test": len(plan.split.get("test", [])),
        "width": cam.width,
        "height": cam.height,
        "kind": scene.kind,
        "ndc": scene.kind == "ndc",
        "ndc_params": scene.ndc,
        "near": scene.near,
        "far": scene.far,
        "pos_scale": scene.pos_scale,
        "focal": cam.fx,
        "background": scene.background,
        "factor": plan.info.get("factor"),
        "has_depth": plan.depth_refs is not None,
        "scale": plan.scale,
    }


def format_summary(d: dict[str, Any]) -> str:
    """A few human-readable lines for a ``summary`` dict."""
    tag = " (built-in scene)" if d.get("builtin") else ""
    views = f"{d['n_views']} views: {d['n_train']} train"
    if d.get("n_val"):
        views += f", {d['n_val']} val"
    views += f", {d['n_test']} test"
    if d.get("ndc"):
        kind = (f"forward-facing (NDC, focal {d['ndc_params']['focal']:.2f} px); depth bounds "
                f"{d['near']:.3g} .. {d['far']:.3g}")
    else:
        kind = f"bounded: near {d['near']:.3g}, far {d['far']:.3g}, pos_scale {d['pos_scale']:.3g}"
    bg = ", ".join(f"{c:g}" for c in d["background"])
    lines = [
        f"{d['format']} dataset{tag}: {d.get('root', '')}",
        f"  {views}",
        f"  {d['width']}x{d['height']} px, focal {d['focal']:.2f} px"
        + (f", factor {d['factor']:g}" if d.get("factor") not in (None, 1) else ""),
        f"  {kind}",
        f"  background [{bg}]" + (", ground-truth depth" if d.get("has_depth") else ""),
    ]
    return "\n".join(lines)
