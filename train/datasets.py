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

Loading happens in two stages: a *plan* (``dataset_plan.DatasetPlan``: parse the pose files, read
image headers only, build the cameras and the scene), made by one planner per format
(``llff_dataset``, ``blender_dataset``, ``nerfstudio_dataset``, ``idr_dataset``), and the pixel
read (``dataset_images``). ``dataset_summary.summary`` stops after the plan, so it is fast even for
large datasets. This module holds the entry point: the ``Dataset`` type, format detection and
``load_dataset``.
"""

from __future__ import annotations

import re
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from nerdf.runtime.cameras import Camera
from nerdf.runtime.contract import SceneInfo
from nerdf.train.blender_dataset import plan_blender
from nerdf.train.dataset_images import area_downsample, read_depth, read_image
from nerdf.train.dataset_plan import (
    LLFF_HOLDOUT,
    SPLITS,
    DatasetError,
    DatasetPlan,
    finite_number,
    to_loaded,
    whole_option,
)
from nerdf.train.idr_dataset import IDR_CAMERA_FILES, plan_idr
from nerdf.train.llff_dataset import plan_llff
from nerdf.train.nerfstudio_dataset import plan_nerfstudio

FORMATS = ("llff", "blender", "nerfstudio", "idr")
# What the loader does with photos taken through a lens with distortion or a fisheye:
# "undistort" them to pinhole images (train/undistort.py, the default) or "ignore" the lens and
# train on them as if they were pinhole (a warning says so).
DISTORTION_POLICIES = ("undistort", "ignore")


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
        return to_loaded(self.world_from_file, self.scale, np.asarray(c2w_file, np.float64))


# ----------------------------------------------------------------------------------------------
# Detection and loading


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


_PLANNERS = {"llff": plan_llff, "blender": plan_blender, "nerfstudio": plan_nerfstudio,
             "idr": plan_idr}


def _stderr_log(msg: str) -> None:
    print(f"nerdf: {msg}", file=sys.stderr, flush=True)


def _check_background(background: Any) -> np.ndarray | None:
    if background is None:
        return None
    bg = np.asarray(background, dtype=np.float64).reshape(-1)
    if bg.shape != (3,) or not np.all(np.isfinite(bg)):
        raise DatasetError(f"background must be 3 finite numbers, got {background!r}")
    return bg


def plan_dataset(path, *, fmt=None, factor=None, background=None, max_views=None, splits=None,
                 holdout=LLFF_HOLDOUT, kind=None, near=None, far=None, distortion="undistort",
                 log: Callable[[str], None] | None = None) -> DatasetPlan:
    """Everything but the pixels: check the options, detect the format and run its planner.

    Arguments as for ``load_dataset``. Logs a default downscale's note, and warns when some kept
    views lack the depth map that others have.
    """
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
            finite_number(value, name)
    plan = _PLANNERS[detected](
        root, factor=whole_option(factor, "factor"), background=_check_background(background),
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
    plan = plan_dataset(path, fmt=fmt, factor=factor, background=background, max_views=max_views,
                        splits=splits, holdout=holdout, kind=kind, near=near, far=far,
                        distortion=distortion, log=log)
    bg = np.asarray(plan.scene.background, np.float32)
    h, w = plan.cameras[0].height, plan.cameras[0].width
    images = np.empty((len(plan.image_paths), h, w, 3), np.float32)
    lenses = plan.lenses or [None] * len(plan.image_paths)
    for k, (p, undo) in enumerate(zip(plan.image_paths, lenses)):
        if undo is None:
            images[k] = read_image(p, bg, plan.source_size, plan.load_factor)
        else:  # undistort at the photo's resolution, then area-average like any other image
            from nerdf.train.undistort import undistort_image

            full = undistort_image(read_image(p, bg, plan.source_size, 1), *undo)
            images[k] = area_downsample(full, plan.load_factor)
    depths = None
    if plan.depth_refs is not None:
        depths = np.empty((len(plan.image_paths), h, w), np.float32)
        for k, ref in enumerate(plan.depth_refs):
            # z-depth scales with the similarity's uniform scale (rotations keep it).
            depths[k] = np.nan if ref is None else area_downsample(
                read_depth(ref, plan.source_size), plan.load_factor)
        depths *= np.float32(plan.scale)
    return Dataset(plan.format, plan.root, plan.cameras, images, plan.split, plan.scene, depths,
                   plan.world_from_file, plan.scale, plan.info, plan.image_paths)
