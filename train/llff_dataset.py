"""The LLFF planner: poses_bounds.npy and images/ or images_<N>/ -> a DatasetPlan.

The loaded frame is NeRF's recentring (``datasets`` gives the details): the depth bounds are
scaled so that BD_FACTOR * min(near) = 1, then the average pose moves to the identity. Views whose
axes all stay within FORWARD_FACING_DEG of the mean axis make a forward-facing ("ndc") scene,
others a bounded one.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from nerdf.runtime import capture_files
from nerdf.runtime.camera_paths import average_pose
from nerdf.runtime.checks import PoseError
from nerdf.train.dataset_images import (
    IMAGE_EXTENSIONS,
    check_stacked_depth,
    find_depths,
    image_shape,
    list_images,
)
from nerdf.train.dataset_plan import (
    BOUNDED_FAR_MARGIN,
    BOUNDED_NEAR_MARGIN,
    MAX_DEFAULT_SIDE,
    DatasetError,
    DatasetPlan,
    builtin_info,
    cap_factor,
    dataset_camera,
    holdout_split,
    read_capture,
    read_scene_json,
    scene_info,
    select_views,
)

# NeRF's LLFF constants: bounds are scaled so that BD_FACTOR * min(near) = 1, and views whose axes
# stay within FORWARD_FACING_DEG of the mean axis are treated as forward-facing (NDC).
BD_FACTOR = 0.75
FORWARD_FACING_DEG = 30.0
# Without a factor LLFF loads at the field's factor 8 (a 4032x3024 capture -> 504x378, the
# resolution the paper and NeRF report) when the capture ships images_8/ or is larger than
# MAX_DEFAULT_SIDE; the planner's note says so in one line.
LLFF_DEFAULT_FACTOR = 8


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
    files = list_images(folder)
    if not files:
        raise DatasetError(f"{folder}: no images (looked for {', '.join(IMAGE_EXTENSIONS)})")
    h, w, _ = image_shape(files[0])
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
    cap = cap_factor((h0 // load_factor, w0 // load_factor))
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


def plan_llff(root: Path, *, factor, background, max_views, splits, holdout, kind, near, far,
              **_) -> DatasetPlan:
    pb = root / "poses_bounds.npy"
    capture = read_capture(capture_files.read_llff, pb)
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
    files = list_images(folder)
    if len(files) != n:
        raise DatasetError(f"{folder}: {len(files)} images but {pb.name} has {n} poses")
    for f in files[1:]:
        size = image_shape(f)[:2]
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

    meta = read_scene_json(root)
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

    keep, split = select_views(holdout_split(n, holdout), splits, max_views)
    total = ratio * load_factor
    h, w = h0 // load_factor, w0 // load_factor
    focal = float(hwf[2]) / total
    cameras = [dataset_camera(loaded[i], (focal, focal), (w / 2.0, h / 2.0), (h, w), files[i].stem,
                              f"{pb} view {i}") for i in keep]
    scene = scene_info(kind, near_v, far_v, bg, cameras, split, pos_scale, pb, world_from_file)

    check_stacked_depth(root / "depth.npy", n, (h0, w0))
    all_refs = find_depths(root, files, [None] * n, [(root / "depth.npy", list(range(n)))])
    info = {**builtin_info(meta), "factor": total, "image_dir": folder.name,
            "capture_format": capture.format,
            "file_c2w": file_c2w[keep], "view_ids": keep, "bounds": bounds_loaded[keep],
            "max_axis_angle_deg": float(angles.max()), "default_downscale": note}
    return DatasetPlan("llff", root, cameras, [files[i] for i in keep], split, scene,
                       world_from_file, scale, (h0, w0), load_factor,
                       None if all_refs is None else [all_refs[i] for i in keep], info)
