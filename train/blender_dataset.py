"""The Blender (NeRF-synthetic) planner: transforms_{train,val,test}.json and their images -> a
DatasetPlan. The loaded frame is the file's (identity, scale 1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerdf.runtime import capture_files
from nerdf.train.dataset_images import check_stacked_depth, find_depths, frame_image, same_size
from nerdf.train.dataset_plan import (
    SPLITS,
    DatasetPlan,
    builtin_info,
    plan_lenses,
    read_capture,
    read_scene_json,
    scaled_cameras,
    scene_info,
    select_views,
    stored_factor,
    view_intrinsics,
)

# near / far unless scene.json or the near/far arguments say otherwise.
BLENDER_NEAR, BLENDER_FAR = 2.0, 6.0


def plan_blender(root: Path, *, factor, background, max_views, splits, near, far,
                 distortion="undistort", **_) -> DatasetPlan:
    split_of, files, rels, views = {}, [], [], []
    for s in SPLITS:
        path = root / f"transforms_{s}.json"
        if not path.is_file():
            continue
        capture = read_capture(capture_files.read_transforms, path)
        split_of[s] = []
        for view in capture.views:
            img = frame_image(root, view.image, view.where)
            split_of[s].append(len(files))
            files.append(img)
            rels.append(img.relative_to(root) if img.is_relative_to(root) else None)
            views.append(view)
    n = len(files)
    size = same_size(files)
    intr = [view_intrinsics(v, size, f"{v.where.rsplit(': frame', 1)[0]}: missing key "
                                 f"'camera_angle_x' (or fl_x)") for v in views]
    lenses, intr, lens_report = plan_lenses(views, intr, size, distortion)

    meta = read_scene_json(root)
    near_v = near if near is not None else float((meta or {}).get("near", BLENDER_NEAR))
    far_v = far if far is not None else float((meta or {}).get("far", BLENDER_FAR))
    bg = background if background is not None else np.asarray(
        (meta or {}).get("background", [1.0, 1.0, 1.0]), np.float64)
    load_factor, note = stored_factor(factor, size, root)
    keep, split = select_views(split_of, splits, max_views)
    cameras = scaled_cameras([views[i].c2w for i in keep], [intr[i] for i in keep], size,
                             load_factor, [files[i].stem for i in keep],
                             [views[i].where for i in keep])
    scene = scene_info("bounded", near_v, far_v, bg, cameras, split, far_v, root, np.eye(4))

    stacked = [(root / f"depth_{s}.npy", idx) for s, idx in split_of.items()]
    stacked.append((root / "depth.npy", list(range(n))))
    for s, idx in split_of.items():
        check_stacked_depth(root / f"depth_{s}.npy", len(idx), size)
    check_stacked_depth(root / "depth.npy", n, size)
    refs = find_depths(root, files, rels, stacked)
    info = {**builtin_info(meta), "factor": load_factor, "image_dir": None,
            "capture_format": capture_files.BLENDER,
            "file_c2w": np.stack([views[i].c2w for i in keep]), "view_ids": keep,
            "default_downscale": note, "lens": lens_report}
    return DatasetPlan("blender", root, cameras, [files[i] for i in keep], split, scene,
                       np.eye(4), 1.0, size, load_factor,
                       None if refs is None else [refs[i] for i in keep], info,
                       [lenses[i] for i in keep])
