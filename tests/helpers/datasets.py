"""Synthetic dataset folders with real PNGs, as the loaders read them: LLFF (poses_bounds.npy),
Blender (transforms_*.json, RGBA), nerfstudio (transforms.json) and IDR / NeuS
(cameras_sphere.npz); each writer returns the truth it wrote. Also where the development datasets
live (``SHARED_DATA``, ../shared/data beside the checkout; tests skip when it is absent)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from helpers.poses import forward_facing_poses, orbit_poses

REPO = Path(__file__).resolve().parents[2]
SHARED_DATA = REPO.parent / "shared" / "data"
RNG_SEED = 7


def write_png(path: Path, pixels_u8: np.ndarray) -> None:
    """Write [H, W, C] uint8 (or uint16) as a PNG, alpha stored as given (unassociated)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w, c = pixels_u8.shape
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(w, h, c, str(pixels_u8.dtype))
    spec.attribute("oiio:UnassociatedAlpha", 1)
    assert out.open(str(path), spec), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(pixels_u8))
    out.close()


def to_llff_rows(c2w: np.ndarray, hwf, bounds: np.ndarray) -> np.ndarray:
    """poses_bounds.npy rows [n, 17] from OpenGL c2w: columns [down, right, back, t, hwf]."""
    n = len(c2w)
    mats = np.zeros((n, 3, 5))
    mats[:, :, 0] = -c2w[:, :3, 1]
    mats[:, :, 1] = c2w[:, :3, 0]
    mats[:, :, 2] = c2w[:, :3, 2]
    mats[:, :, 3] = c2w[:, :3, 3]
    mats[:, :, 4] = np.asarray(hwf, float)
    return np.concatenate([mats.reshape(n, 15), bounds], axis=1)


def make_llff(root: Path, *, n=10, full=(12, 16), focal=14.0, folder="images", stored=None,
              c2w=None, seed=RNG_SEED) -> dict:
    """An LLFF folder; images in ``folder`` at size ``stored`` (default full). Returns truth."""
    rng = np.random.default_rng(seed)
    c2w = forward_facing_poses(n, rng) if c2w is None else c2w
    bounds = np.stack([rng.uniform(2.0, 3.0, n), rng.uniform(8.0, 12.0, n)], axis=1)
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "poses_bounds.npy", to_llff_rows(c2w, (full[0], full[1], focal), bounds))
    h, w = stored or full
    pixels = rng.integers(0, 256, size=(n, h, w, 3), dtype=np.uint8)
    paths = []
    for i in range(n):
        paths.append(root / folder / f"IMG_{i:03d}.png")
        write_png(paths[-1], pixels[i])
    return {"c2w": c2w, "bounds": bounds, "pixels": pixels, "paths": paths, "focal": focal}


def make_blender(root: Path, *, counts=(3, 2, 2), size=(6, 8), angle=0.8, seed=RNG_SEED,
                 scene=None) -> dict:
    """A Blender folder: transforms_{train,val,test}.json, RGBA PNGs (paths without extension)."""
    rng = np.random.default_rng(seed)
    truth = {"pixels": [], "c2w": [], "names": []}
    k = 0
    for split, count in zip(("train", "val", "test"), counts):
        if count == 0:
            continue
        frames = []
        for i in range(count):
            c2w = orbit_poses(11)[k % 11]
            rgba = rng.integers(0, 256, size=(*size, 4), dtype=np.uint8)
            rgba[0, 0, 3], rgba[0, 1, 3] = 0, 255  # a transparent and an opaque pixel
            write_png(root / split / f"r_{i}.png", rgba)
            frames.append({"file_path": f"./{split}/r_{i}", "rotation": 0.1,
                           "transform_matrix": c2w.tolist()})
            truth["pixels"].append(rgba)
            truth["c2w"].append(c2w)
            truth["names"].append(f"{split}/r_{i}")
            k += 1
        (root / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": angle, "frames": frames}))
    if scene is not None:
        (root / "scene.json").write_text(json.dumps(scene))
    return truth


def make_nerfstudio(root: Path, *, n=10, size=(6, 8), seed=RNG_SEED, extra=None,
                    frame_extra=None) -> dict:
    rng = np.random.default_rng(seed)
    c2w = orbit_poses(n, radius=3.0)
    c2w[:, :3, 3] += np.array([10.0, -4.0, 2.0])  # off-centre, to see the recentring
    frames = []
    pixels = rng.integers(0, 256, size=(n, *size, 3), dtype=np.uint8)
    for i in range(n):
        write_png(root / "images" / f"frame_{i:05d}.png", pixels[i])
        frames.append({"file_path": f"images/frame_{i:05d}.png",
                       "transform_matrix": c2w[i].tolist(), **((frame_extra or {}).get(i, {}))})
    data = {"camera_model": "OPENCV", "fl_x": 9.0, "fl_y": 9.5, "cx": 4.1, "cy": 2.9,
            "w": size[1], "h": size[0], "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "frames": frames, **(extra or {})}
    (root / "transforms.json").write_text(json.dumps(data))
    return {"c2w": c2w, "pixels": pixels}


def make_idr(root: Path, *, n=8, size=(6, 8), seed=RNG_SEED, centre=(0.3, -0.2, 5.0),
             radius=2.5, file="cameras_sphere.npz") -> dict:
    """An IDR / NeuS capture: image/NNNNNN.png and cameras_sphere.npz (world_mat_i = K [R | t]
    in OpenCV axes, scale_mat_i: the unit sphere -> the object's sphere in the world)."""
    rng = np.random.default_rng(seed)
    h, w = size
    K = np.array([[9.0, 0.0, 4.2, 0.0], [0.0, 9.5, 2.8, 0.0], [0.0, 0.0, 1.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0]])
    scale_mat = np.diag([radius, radius, radius, 1.0])
    scale_mat[:3, 3] = centre
    c2w = orbit_poses(n, radius=3.0)
    c2w[:, :3, 3] = c2w[:, :3, 3] * radius + np.asarray(centre)  # cameras outside the sphere
    arrays, pixels = {}, rng.integers(0, 256, size=(n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        cv = c2w[i].copy()
        cv[:3, 1:3] *= -1.0  # OpenGL -> OpenCV axes
        arrays[f"world_mat_{i}"] = K @ np.linalg.inv(cv)
        arrays[f"scale_mat_{i}"] = scale_mat
        write_png(root / "image" / f"{i:06d}.png", pixels[i])
    np.savez(root / file, **arrays)
    return {"c2w": c2w, "pixels": pixels, "K": K[:3, :3], "scale_mat": scale_mat}


def corrupt_png(path: Path) -> None:
    """Overwrite ``path`` with a PNG signature followed by garbage."""
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"not really a png" * 4)
