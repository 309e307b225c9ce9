"""What every method of a stability case is scored on, and how one render is scored.

The held-out views of a case (with the analytic scene's region masks on built-in cases), the
extrapolated cameras of the forward case with exact ground truth rendered from the analytic field,
and score_view: PSNR of one render, whole and inside each region.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from nerdf.bench.stability_cases import REGIONS, Case, StabilitySettings
from nerdf.runtime.cameras import Camera, camera_rays

# --------------------------------------------------------------------------- cameras and truth


def _mean_rotation(rots: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of [N, 3, 3] rotations (SVD projection of their sum)."""
    u, _, vt = np.linalg.svd(rots.sum(0))
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def extrapolation_cameras(train_cams: list[Camera], factors: list[float], like: Camera,
                          n_directions: int = 4) -> list[dict[str, Any]]:
    """Cameras at ``factor`` times the spread of the training positions, still aimed at the scene.

    The mean training position moves along the two principal axes of the training positions
    (directions at 360/n_directions degree steps in that plane) by factor times the largest
    extent of the training positions along that direction's axis. Each camera looks at the point
    the training cameras look at (pose_stats.look_at_centre), up along the mean training up, so
    the view keeps the scene in frame and what changes is the viewpoint (a camera translated
    without turning would look past the scene at large factors: easy background, not
    extrapolation); without such a point (parallel optical axes) it keeps the mean training
    rotation. Intrinsics from ``like``. Factor 0 is the mean pose (one camera), 1 the edge of the
    capture, 2 twice as far out.

    Returns:
        [{"factor", "direction" (degrees), "camera"}], in factor order.
    """
    from nerdf.runtime.cameras import look_at
    from nerdf.runtime.pose_stats import look_at_centre

    c2ws = np.stack([c.c2w for c in train_cams])
    pos = c2ws[:, :3, 3]
    mu = pos.mean(0)
    _, _, vt = np.linalg.svd(pos - mu, full_matrices=False)
    axes = vt[:2]
    extent = np.abs((pos - mu) @ axes.T).max(0)                         # [2]
    rot = _mean_rotation(c2ws[:, :3, :3])
    try:
        target = look_at_centre(c2ws)
    except ValueError:
        target = None
    out = []
    for f in factors:
        angles = [0.0] if f == 0 else [360.0 * k / n_directions for k in range(n_directions)]
        for deg in angles:
            a = math.radians(deg)
            eye = mu + f * (math.cos(a) * extent[0] * axes[0] + math.sin(a) * extent[1] * axes[1])
            if target is not None:
                c2w = look_at(eye, target, rot[:, 1])
            else:
                c2w = np.eye(4)
                c2w[:3, :3], c2w[:3, 3] = rot, eye
            cam = Camera(c2w, like.fx, like.fy, like.cx, like.cy, like.width, like.height,
                         f"x{f:g}_{deg:.0f}")
            out.append({"factor": float(f), "direction": deg, "camera": cam})
    return out


def exact_views(analytic, cams: list[Camera], n_samples: int = 1024) -> list[dict[str, np.ndarray]]:
    """Ground truth of a built-in scene at any camera of the loaded frame: the analytic field of
    ``analytic`` (train/teachers.py: AnalyticTeacher) rendered exactly as the dataset's images were
    (train/scene_field.py: render_field over the rig's [near, far] in the file frame), plus the
    region masks of each view.

    Returns:
        per camera {"rgb" [H, W, 3], "masks": {region: bool [H, W]}}.
    """
    import torch

    from nerdf.train import scene_field, scene_rigs, scenes

    field, scale = analytic.field, analytic.file_scale
    near, far = scene_rigs.RIG_BOUNDS[field.kind]
    out = []
    for cam in cams:
        o, d = camera_rays(cam)
        o_file, d_file = analytic.rays_to_file(torch.from_numpy(o), torch.from_numpy(d))
        # camera_rays gives t = z-depth in the loaded frame, scale times the file frame's, so the
        # rig's file-frame bounds are scale times larger in t
        res = scene_field.render_field(field, o_file, d_file, near * scale, far * scale,
                                       n_samples, field.background, parts=True)
        h, w = cam.height, cam.width
        depth = res["depth"].numpy().reshape(h, w) / scale
        masks = scenes.region_masks(res["parts"].numpy().reshape(h, w, -1), depth)
        out.append({"rgb": res["rgb"].numpy().reshape(h, w, 3), "masks": masks})
    return out


def evaluation_views(case: Case, dataset, analytic, settings: StabilitySettings) -> dict[str, list[dict]]:
    """What every method of a case is scored on, the same for every seed: {"test": held-out views
    (with region masks on built-in cases), "extrapolation": extrapolated cameras with exact ground
    truth (cases that extrapolate)}; each view {"camera", "rgb", "pose_risk", ["masks"],
    ["factor", "direction"]}."""
    from nerdf.runtime.pose_stats import pose_risk

    train_cams, _ = dataset.subset("train")
    test_cams, test_images = dataset.subset("test")
    views = {"test": [{"camera": c, "rgb": img} for c, img in zip(test_cams, test_images)]}
    if analytic is not None:
        for v, ex in zip(views["test"], exact_views(analytic, test_cams)):
            v["masks"] = ex["masks"]
    if case.extrapolate:
        extra = extrapolation_cameras(train_cams, settings.factors, test_cams[0],
                                      settings.directions)
        for v, ex in zip(extra, exact_views(analytic, [e["camera"] for e in extra])):
            v.update(rgb=ex["rgb"], masks=ex["masks"])
        views["extrapolation"] = extra
    dist = dataset.scene.pose_distribution
    for v in (v for group in views.values() for v in group):
        v["pose_risk"] = float(pose_risk(dist, v["camera"].c2w))
    return views


# --------------------------------------------------------------------------- scoring


def score_view(rgb: np.ndarray, gt: np.ndarray, masks: dict | None) -> dict[str, Any]:
    """PSNR (whole image and inside each non-empty region mask) of one render; a render with
    NaN/Inf is scored as non-finite (no PSNR), which the report counts."""
    from nerdf.runtime.metrics import psnr
    from nerdf.train.evaluation import ssim

    finite = bool(np.all(np.isfinite(rgb)))
    row: dict[str, Any] = {"finite": finite}
    if not finite:
        return row
    row["psnr"], row["ssim"] = psnr(rgb, gt), ssim(rgb, gt)
    if masks:
        row["regions"] = {k: psnr(rgb, gt, masks[k]) for k in REGIONS
                          if k in masks and int(masks[k].sum()) >= 4}
    return row
