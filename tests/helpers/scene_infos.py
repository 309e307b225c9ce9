"""The two SceneInfos most tests build students for, 32x24 pixels (``W``, ``H``): a
forward-facing NDC scene and a bounded orbit scene, each with a default camera and the
pose statistics of its six or eight training cameras."""

from __future__ import annotations

import numpy as np

from nerdf.runtime.cameras import Camera, look_at
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.pose_stats import pose_distribution

W, H = 32, 24
Y_UP = (0.0, 1.0, 0.0)  # the bounded scene's cameras orbit in the x-z plane


def ndc_scene() -> SceneInfo:
    cams = []
    for k in range(6):
        c2w = np.eye(4)
        c2w[:3, 3] = [0.1 * np.cos(k), 0.05 * np.sin(k), 0.02 * k]
        cams.append(c2w)
    cam = Camera(cams[0], 30.0, 30.0, W / 2, H / 2, W, H)
    return SceneInfo(kind="ndc", near=1.0, far=8.0, background=[0.0, 0.0, 0.0],
                     ndc={"width": W, "height": H, "focal": 30.0, "near": 1.0},
                     default_camera=cam.to_dict(),
                     pose_distribution=pose_distribution(np.stack(cams), "forward"))


def bounded_scene() -> SceneInfo:
    cams = [look_at([4 * np.cos(a), 1.0, 4 * np.sin(a)], np.zeros(3), up=Y_UP)
            for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    cam = Camera.from_fov(cams[0], 45.0, W, H)
    return SceneInfo(kind="bounded", near=2.0, far=6.0, background=[1.0, 1.0, 1.0],
                     pos_scale=2.0, default_camera=cam.to_dict(),
                     pose_distribution=pose_distribution(np.stack(cams), "orbit"))
