"""Held-out evaluation: render cameras in chunks and score them (PSNR, SSIM via kornia, depth error)."""

from __future__ import annotations

from typing import Callable

import kornia
import numpy as np
import torch

from nerdf.runtime.cameras import Camera, camera_rays
from nerdf.runtime.metrics import psnr

RenderFn = Callable[[torch.Tensor, torch.Tensor], dict]


@torch.no_grad()
def render_camera(render: RenderFn, cam: Camera, chunk: int = 8192) -> dict[str, np.ndarray]:
    """Render all pixels of a camera with ``render(rays_o, rays_d) -> {"rgb", "depth", ...}``.

    Returns:
        {"rgb": [H, W, 3], "depth": [H, W], "opacity": [H, W]} float32 numpy arrays.
    """
    o, d = camera_rays(cam)
    o, d = torch.from_numpy(o), torch.from_numpy(d)
    parts: dict[str, list[torch.Tensor]] = {"rgb": [], "depth": [], "opacity": []}
    for i in range(0, o.shape[0], chunk):
        out = render(o[i:i + chunk], d[i:i + chunk])
        for key in parts:
            parts[key].append(getattr(out, key) if not isinstance(out, dict) else out[key])
    shape = (cam.height, cam.width)
    return {
        "rgb": torch.cat(parts["rgb"]).reshape(*shape, 3).float().cpu().numpy(),
        "depth": torch.cat(parts["depth"]).reshape(shape).float().cpu().numpy(),
        "opacity": torch.cat(parts["opacity"]).reshape(shape).float().cpu().numpy(),
    }


def ssim(pred: np.ndarray, target: np.ndarray) -> float:
    """Mean SSIM (kornia, 11x11 Gaussian window) of [H, W, 3] images in [0, 1]."""
    to_nchw = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float().permute(2, 0, 1)[None]
    value = kornia.metrics.ssim(to_nchw(np.clip(pred, 0, 1)), to_nchw(target), window_size=11)
    return float(value.mean())


def depth_errors(depth: np.ndarray, reference: np.ndarray, near: float) -> dict[str, float]:
    """Depth [H, W] (world t) against a reference depth map of the same view.

    Returns {"abs_rel": mean |t - t_ref| / t_ref, "disparity_mae": mean |near / t - near / t_ref|};
    the disparity error weighs near surfaces most and stays bounded where a forward-facing
    capture's background recedes to infinity (NDC s = 1 - near / z). Pixels whose reference is
    not a positive finite depth are skipped.
    """
    valid = np.isfinite(reference) & (reference > 0) & np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return {"abs_rel": float("nan"), "disparity_mae": float("nan")}
    t, ref = depth[valid], reference[valid]
    return {"abs_rel": float(np.mean(np.abs(t - ref) / ref)),
            "disparity_mae": float(np.mean(np.abs(near / t - near / ref)))}


def evaluate_views(render: RenderFn, cameras: list[Camera], images: np.ndarray,
                   depths: np.ndarray | None = None, chunk: int = 8192,
                   reference_depths: list[np.ndarray] | None = None, near: float = 1.0,
                   keep_depths: bool = False) -> dict:
    """Score renders of held-out cameras against their images (and depths when given).

    Args:
        depths: ground-truth depth maps [n, H, W] (built-in scenes) -> "depth_abs_rel".
        reference_depths: another renderer's depth maps of the same views (the teacher's, on a
            real capture without ground truth) -> "depth_abs_rel_vs_teacher" and
            "disparity_error_vs_teacher" (``depth_errors`` with ``near``).
        keep_depths: also return this renderer's depth maps under "depth_maps" (not per view).
    Returns:
        {"psnr", "ssim", the depth errors asked for, "per_view": [...], "n_views"}; PSNR is the
        mean of per-view PSNRs, as NeRF papers report it.
    """
    per_view, depth_maps = [], []
    for i, cam in enumerate(cameras):
        out = render_camera(render, cam, chunk)
        row = {"psnr": psnr(out["rgb"], images[i]), "ssim": ssim(out["rgb"], images[i])}
        if depths is not None:
            gt = depths[i]
            valid = np.isfinite(gt) & (gt > 0)
            row["depth_abs_rel"] = float(np.mean(np.abs(out["depth"][valid] - gt[valid]) / gt[valid]))
        if reference_depths is not None:
            err = depth_errors(out["depth"], reference_depths[i], near)
            row["depth_abs_rel_vs_teacher"] = err["abs_rel"]
            row["disparity_error_vs_teacher"] = err["disparity_mae"]
        if keep_depths:
            depth_maps.append(out["depth"])
        per_view.append(row)
    summary = {k: float(np.mean([r[k] for r in per_view])) for k in per_view[0]}
    result = {**summary, "n_views": len(per_view), "per_view": per_view}
    if keep_depths:
        result["depth_maps"] = depth_maps
    return result


def weight_statistics(weights: torch.Tensor) -> dict[str, float]:
    """How a renderer spends its compositing weights along rays, weights [R, M] (>= 0).

    Returns means over rays of: "opacity" (sum of weights), "peak" (the largest weight's share
    of the ray's opacity; 1: all colour from one sample, a surface) and "effective_samples"
    (exp of the entropy of the normalised weights; 1 for a one-hot ray, M for a uniform fog).
    A distribution head that learned geometry looks like its teacher here; one that renders a
    fog of colour along every ray is a light field with extra steps.
    """
    w = weights.float().clamp_min(0.0)
    opacity = w.sum(-1)
    p = w / opacity.clamp_min(1e-10)[:, None]
    entropy = -(p * torch.log(p.clamp_min(1e-12))).sum(-1)
    solid = opacity > 1e-3
    return {"opacity": float(opacity.mean()),
            "peak": float(p.max(-1).values[solid].mean()) if solid.any() else float("nan"),
            "effective_samples": float(torch.exp(entropy[solid]).mean()) if solid.any()
            else float("nan")}
