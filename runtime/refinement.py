"""A frame model's frame, refined where it is least sure: the full-resolution student evaluated
again, one ray a pixel, where the upsampled colour changes fastest (numpy around two graphs).

A frame model (upsample f > 1, runtime/upsampling.py) evaluates one ray per f x f block and
upsamples the maps; what it loses is the texture finer than a block (horns, 8 held-out views:
-1.2 dB at f = 2). Those losses sit where the upsampled colour changes fastest, so

    score(p)  = max over the 3 x 3 pixels q around p of  sum_c |dx rgb_c(q)| + |dy rgb_c(q)|
    refined   = the ceil(fraction * H * W) pixels of largest score

are rendered again by the per-ray student the frame model was made from, and their colour,
depth and opacity replace the upsampled ones. (The 3 x 3 maximum: a block's error spreads over
its neighbours.) A frame then costs the frame model's render plus ``fraction`` of a
full-resolution one. On horns (D2 W128 int8, x2) 10% of the pixels took the frame from 1.17 dB
to 0.60 dB under the full-resolution student (BENCHMARKS.md issue 24).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .cameras import Camera, rays_for_pixels

DEFAULT_FRACTION = 0.1


def refinement_scores(rgb: np.ndarray) -> np.ndarray:
    """[H, W, 3] colour -> [H, W] scores: the local colour gradient, widened by a 3x3 maximum."""
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be [H, W, 3], got {rgb.shape}")
    gx = np.abs(np.diff(rgb, axis=1, append=rgb[:, -1:]))
    gy = np.abs(np.diff(rgb, axis=0, append=rgb[-1:]))
    grad = (gx + gy).sum(-1)
    padded = np.pad(grad, 1, mode="edge")
    h, w = grad.shape
    return np.max([padded[i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=0)


def refined_pixels(scores: np.ndarray, fraction: float) -> np.ndarray:
    """Row-major indices of the ceil(fraction * pixels) largest scores (ties broken by index)."""
    n = scores.size
    k = min(n, max(0, math.ceil(fraction * n)))
    if k == 0:
        return np.zeros(0, np.int64)
    flat = scores.reshape(-1)
    if k == n:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.argpartition(-flat, k - 1)[:k]).astype(np.int64)


class FrameRefiner:
    """render_camera(cam) -> the frame model's frame with ``fraction`` of its pixels rendered
    again by ``ray_model`` (same keys and shapes as NerdfModel.render_camera).

    Args:
        frame_model: a NerdfModel with upsample > 1; ray_model: the per-ray NerdfModel of the
            same scene (upsample 1), the student the frame model was made from;
        fraction: the share of pixels rendered again, in (0, 1].
    """

    def __init__(self, frame_model: Any, ray_model: Any, fraction: float = DEFAULT_FRACTION
                 ) -> None:
        if getattr(frame_model, "upsample", 1) <= 1:
            raise ValueError(f"{frame_model.path.name} is not a frame model (upsample 1): "
                             "refinement needs one that upsamples")
        if getattr(ray_model, "upsample", 1) != 1:
            raise ValueError(f"{ray_model.path.name} renders whole frames (upsample "
                             f"{ray_model.upsample}): the refining model must render single rays")
        if frame_model.scene.to_dict() != ray_model.scene.to_dict():
            raise ValueError(f"{frame_model.path.name} and {ray_model.path.name} are models of "
                             "different scenes")
        if not 0.0 < float(fraction) <= 1.0:
            raise ValueError(f"refinement fraction must be in (0, 1], got {fraction}")
        self.frame_model, self.ray_model, self.fraction = frame_model, ray_model, float(fraction)
        self.upsample = frame_model.upsample     # rendered as whole frames (bench.sweep)
        self.path = frame_model.path
        self.metadata = frame_model.metadata
        self.scene = frame_model.scene

    def render_camera(self, cam: Camera, chunk: int | None = None) -> dict[str, np.ndarray]:
        kwargs = {} if chunk is None else {"chunk": chunk}
        out = self.frame_model.render_camera(cam, **kwargs)
        idx = refined_pixels(refinement_scores(out["rgb"]), self.fraction)
        w = cam.width
        o, d = rays_for_pixels(cam, (idx % w) + 0.5, (idx // w) + 0.5)
        fresh = self.ray_model.render_rays(o.astype(np.float32), d.astype(np.float32), **kwargs)
        for key, value in fresh.items():
            flat = out[key].reshape(-1, *out[key].shape[2:])   # a copy only if not contiguous
            flat[idx] = value
            out[key] = flat.reshape(out[key].shape)
        return out
