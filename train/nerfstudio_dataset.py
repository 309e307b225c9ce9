"""The nerfstudio / instant-ngp planner: transforms.json and its images -> a DatasetPlan.

The loaded frame: translated so the camera centroid is the origin and uniformly scaled so the
farthest camera is at distance 1 (``centre_and_scale``); no rotation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerdf.runtime import capture_files
from nerdf.runtime.capture_files import CaptureFile
from nerdf.train.dataset_images import check_stacked_depth, find_depths, frame_image, same_size
from nerdf.train.dataset_plan import (
    DatasetError,
    DatasetPlan,
    builtin_info,
    holdout_split,
    plan_lenses,
    read_capture,
    read_scene_json,
    scaled_cameras,
    scene_info,
    select_views,
    stored_factor,
    to_loaded,
    view_intrinsics,
)

# Unless scene.json or the near/far arguments say otherwise: the content is assumed to lie inside
# the sphere through the farthest camera (radius 1), and 2 is that sphere's diameter.
NERFSTUDIO_NEAR, NERFSTUDIO_FAR = 0.05, 2.0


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


def centre_and_scale(c2w: np.ndarray) -> tuple[np.ndarray, float]:
    """nerfstudio's loaded frame: (world_from_file moving the camera centroid to the origin and
    the farthest camera to distance 1, that scale)."""
    centres = c2w[:, :3, 3]
    centroid = centres.mean(0)
    radius = float(np.linalg.norm(centres - centroid, axis=1).max())
    scale = 1.0 / radius if radius > 1e-9 else 1.0
    world_from_file = np.diag([scale, scale, scale, 1.0])
    world_from_file[:3, 3] = -scale * centroid
    return world_from_file, scale


def plan_nerfstudio(root: Path, *, factor, background, max_views, splits, holdout, near, far,
                    distortion="undistort", **_) -> DatasetPlan:
    path = root / "transforms.json"
    capture = read_capture(capture_files.read_transforms, path)
    views = capture.views
    files = [frame_image(root, v.image, v.where) for v in views]
    size = same_size(files)
    intr = [view_intrinsics(v, size, f"{v.where}: no intrinsics (needs fl_x or camera_angle_x at "
                                 f"the top level or in the frame)") for v in views]
    lenses, intr, lens_report = plan_lenses(views, intr, size, distortion)
    n = len(files)

    file_c2w = np.stack([v.c2w for v in views])
    world_from_file, scale = centre_and_scale(file_c2w)
    loaded = to_loaded(world_from_file, scale, file_c2w)

    meta = read_scene_json(root)
    near_v = near if near is not None else (
        scale * float(meta["near"]) if meta and "near" in meta else NERFSTUDIO_NEAR)
    far_v = far if far is not None else (
        scale * float(meta["far"]) if meta and "far" in meta else NERFSTUDIO_FAR)
    bg = background if background is not None else np.asarray(
        (meta or {}).get("background", [0.0, 0.0, 0.0]), np.float64)
    split_all = _named_split(capture, files, root) or holdout_split(n, holdout)
    keep, split = select_views(split_all, splits, max_views)
    load_factor, note = stored_factor(factor, size, root)
    cameras = scaled_cameras([loaded[i] for i in keep], [intr[i] for i in keep], size,
                             load_factor, [files[i].stem for i in keep],
                             [views[i].where for i in keep])
    scene = scene_info("bounded", near_v, far_v, bg, cameras, split, far_v, path, world_from_file)

    rels = [f.relative_to(root) if f.is_relative_to(root) else None for f in files]
    check_stacked_depth(root / "depth.npy", n, size)
    refs = find_depths(root, files, rels, [(root / "depth.npy", list(range(n)))])
    info = {**builtin_info(meta), "factor": load_factor, "image_dir": None,
            "capture_format": capture.format,
            "file_c2w": file_c2w[keep], "view_ids": keep,
            "default_downscale": note, "lens": lens_report,
            "ignored_keys": sorted(capture.frame_keys)}
    return DatasetPlan("nerfstudio", root, cameras, [files[i] for i in keep], split, scene,
                       world_from_file, scale, size, load_factor,
                       None if refs is None else [refs[i] for i in keep], info,
                       [lenses[i] for i in keep])
