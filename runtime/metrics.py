"""Image quality, torch-free: the one PSNR every stage reports (training, export, bench, render).
"""

from __future__ import annotations

import math

import numpy as np

MIN_MSE = 1e-12  # PSNR of a perfect match: 120 dB, not infinity


def psnr_from_mse(mse: float) -> float:
    """10 log10(1 / MSE) in dB for images in [0, 1]."""
    return float(-10.0 * math.log10(max(float(mse), MIN_MSE)))


def psnr(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of images in [0, 1] (the prediction clipped to [0, 1]), optionally only inside
    a boolean [H, W] mask (NaN for an empty mask)."""
    diff = (np.clip(pred, 0, 1) - target) ** 2
    if mask is not None:
        if not mask.any():
            return float("nan")
        diff = diff[mask]
    return psnr_from_mse(float(diff.mean()))
