"""The IDR / NeuS planner: cameras_sphere.npz (or cameras.npz) and the photos beside it -> a
DatasetPlan. The loaded frame is the capture's object sphere (scale_mat) when it gives one, else
nerfstudio's normalisation of the cameras."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerdf.runtime import capture_files
from nerdf.train.dataset_images import same_size
from nerdf.train.dataset_plan import (
    BOUNDED_FAR_MARGIN,
    BOUNDED_NEAR_MARGIN,
    DatasetError,
    DatasetPlan,
    builtin_info,
    holdout_split,
    read_capture,
    read_scene_json,
    scaled_cameras,
    scene_info,
    select_views,
    stored_factor,
    to_loaded,
)
from nerdf.train.nerfstudio_dataset import centre_and_scale

IDR_CAMERA_FILES = ("cameras_sphere.npz", "cameras.npz")
# IDR / NeuS captures put the object inside the unit sphere (scale_mat); cameras sit outside it.
# near / far: the camera's distance to the sphere's centre -/+ the sphere's radius, with margins.
IDR_SPHERE_RADIUS = 1.0


def plan_idr(root: Path, *, factor, background, max_views, splits, holdout, near, far,
             **_) -> DatasetPlan:
    path = next(root / f for f in IDR_CAMERA_FILES if (root / f).is_file())
    capture = read_capture(capture_files.read_idr, path)
    views = capture.views
    files = read_capture(capture_files.idr_photos, root)
    n = len(views)
    if len(files) != n:
        raise DatasetError(f"{files[0].parent}: {len(files)} images but {path.name} has {n} "
                           f"cameras (world_mat_0..{n - 1})")
    size = same_size(files)
    intr = [v.intrinsics(size[1], size[0]) for v in views]  # pixels, as the projections say

    file_c2w = np.stack([v.c2w for v in views])
    if capture.normalisation is not None:
        world_from_file = capture.normalisation
        scale = float(np.cbrt(np.linalg.det(world_from_file[:3, :3])))
    else:  # no object sphere given: nerfstudio's normalisation of the cameras
        world_from_file, scale = centre_and_scale(file_c2w)
    loaded = to_loaded(world_from_file, scale, file_c2w)
    dist = np.linalg.norm(loaded[:, :3, 3], axis=1)
    near_v = near if near is not None else max(0.05, BOUNDED_NEAR_MARGIN *
                                              float(dist.min() - IDR_SPHERE_RADIUS))
    far_v = far if far is not None else BOUNDED_FAR_MARGIN * float(dist.max() + IDR_SPHERE_RADIUS)
    bg = background if background is not None else np.zeros(3)
    keep, split = select_views(holdout_split(n, holdout), splits, max_views)
    load_factor, note = stored_factor(factor, size, root)
    cameras = scaled_cameras([loaded[i] for i in keep], [intr[i] for i in keep], size,
                             load_factor, [files[i].stem for i in keep],
                             [views[i].where for i in keep])
    scene = scene_info("bounded", near_v, far_v, bg, cameras, split, far_v, path, world_from_file)
    info = {**builtin_info(read_scene_json(root)), "factor": load_factor,
            "image_dir": files[0].parent.name, "capture_format": capture.format,
            "file_c2w": file_c2w[keep], "view_ids": keep, "default_downscale": note, "lens": []}
    return DatasetPlan("idr", root, cameras, [files[i] for i in keep], split, scene,
                       world_from_file, scale, size, load_factor, None, info)
