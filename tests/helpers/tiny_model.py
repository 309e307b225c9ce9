"""A tiny exported NeRDF student with random weights, for smoke tests, load tests and image checks.

Its quality is meaningless; its graph, metadata (a bounded orbit scene with a default camera and
training-pose statistics) and runtime path are the real ones, so the server, the container and the
load script exercise exactly what a trained model would.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nerdf.runtime.cameras import look_at


def orbit_c2ws(n: int = 12, radius: float = 4.0, height: float = 1.0) -> np.ndarray:
    """[n, 4, 4] cameras on a circle around the origin at ``height``, looking at it (z up)."""
    eyes = [np.array([radius * np.cos(a), radius * np.sin(a), height])
            for a in np.linspace(0.0, 2 * np.pi, n, endpoint=False)]
    return np.stack([look_at(e, np.zeros(3), np.array([0.0, 0.0, 1.0])) for e in eyes])


def export_tiny_model(path: str | Path, width: int = 48, height: int = 32, n_views: int = 12,
                      size: str = "small", seed: int = 0,
                      extra_meta: dict[str, Any] | None = None) -> Path:
    """Export a random-weight student of an orbit scene to ``path``.

    Args:
        width, height: the default camera's image size (focal 5/6 of the width).
        n_views: orbit poses the pose statistics are fitted to (the first is the default camera).
        size: "small" (D2 W32 K4, 16 samples) or "tiny" (D2 W16 K2, 8 samples).
    """
    import torch

    from nerdf.export.onnx_export import export_student
    from nerdf.runtime.contract import SceneInfo
    from nerdf.runtime.pose_stats import pose_distribution
    from nerdf.train.student import Student, StudentConfig

    configs = {"small": dict(depth=2, width=32, n_fourier=4, n_points=4, n_samples=16,
                             pe_freqs=4, sh_degrees=2),
               "tiny": dict(depth=2, width=16, n_fourier=2, n_points=2, n_samples=8, pe_freqs=2,
                            sh_degrees=2)}
    if size not in configs:
        raise ValueError(f"size must be one of {sorted(configs)}, got {size!r}")
    c2ws = orbit_c2ws(n_views)
    focal = width * 5.0 / 6.0
    default = {"camera_to_world": c2ws[0].tolist(), "fx": focal, "fy": focal, "cx": width / 2.0,
               "cy": height / 2.0, "width": width, "height": height}
    scene = SceneInfo(kind="bounded", near=2.0, far=6.0, background=[1.0, 1.0, 1.0],
                      pos_scale=2.0, default_camera=default,
                      pose_distribution=pose_distribution(c2ws, "orbit"))
    torch.manual_seed(seed)
    export_student(Student(StudentConfig(**configs[size]), scene), Path(path), bench=False,
                   extra_meta=dict(extra_meta or {}))
    return Path(path)
