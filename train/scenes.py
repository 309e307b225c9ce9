"""The built-in procedural scenes written as datasets: ``make_scene`` renders the analytic field
(``scene_field``) from one of its rigs (``scene_rigs``) by dense quadrature and writes the views,
their ground-truth depth and evaluation masks, in the LLFF (forward rig) or Blender (orbit rig)
layout, all or nothing (``runtime.files.build_folder``).

forward (LLFF layout)::

    poses_bounds.npy      [N, 17] float64: 3x5 [down, right, back | translation | (H, W, focal)]
                          row-major, then near, far (0.1 / 99.9 percentiles of the view's gt depth)
    images/000.png ...    RGB 8-bit, at the written size (hwf in poses_bounds is that size too)
    depth/000.npy ...     [H, W] float32 gt depth (camera z-depth, world units of this frame)
    masks/000.npz ...     bool [H, W] arrays "thin", "texture", "transparent", "edge"
    scene.json

orbit (Blender layout)::

    transforms_{train,val,test}.json   camera_angle_x, frames[].file_path ("./train/r_0", no
                                        extension), frames[].transform_matrix (4x4 c2w, row-major)
    train/r_0.png ...     RGBA 8-bit, straight (not premultiplied) colour, alpha = opacity, so
                          rgb * a + background * (1 - a) reproduces the composited gt.
                          NB: OpenImageIO's reader premultiplies by default; pass the config
                          attribute "oiio:UnassociatedAlpha" = 1 to read the stored values
    depth/train/r_0.npy   [H, W] float32 gt depth, as above (far where nothing is hit)
    masks/train/r_0.npz   as above
    scene.json            (val/, depth/val/, masks/val/ hold copies of the test views)

Masks (issue E measures PSNR inside them), per pixel, from the per-part compositing weights:
    thin         the rod's weight >= 0.25
    texture      the box's weight >= 0.5
    transparent  the ellipsoid's weight >= 0.1
    edge         depth discontinuity: some 4-neighbour's gt depth differs by > 4% of this pixel's
                 depth (both sides of a jump, so a 2-pixel band; silhouettes against the orbit
                 background count, since missed rays have depth far)
The masks overlap (the rod's outline is both "thin" and "edge").

scene.json: {"generator": "nerdf builtin", "version", "rig", "seed", "n_views", "width", "height",
"near", "far", "background", "kind", "n_samples", "fov_x_deg", "up", "views": [{"image", "depth",
"masks", "split"}]}; "kind" is the SceneInfo kind ("ndc" for forward, "bounded" for orbit), "up" the
up vector the rig's cameras were aimed with (forward: +y, the floor being the back wall; orbit:
+z). Poses and depths are in the generation frame, the same frame ``builtin_teacher`` answers in
(an LLFF loader that recentres/rescales must map the teacher's points the same way).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from nerdf.runtime.cameras import Camera, camera_rays
from nerdf.runtime.capture_files import llff_row
from nerdf.runtime.files import build_folder
from nerdf.train.scene_field import DEFAULT_BACKGROUND, PART_NAMES, AnalyticField, render_field
from nerdf.train.scene_rigs import FOV_X_DEG, RIG_BOUNDS, RIGS, SceneError, forward_rig, orbit_rig

MASK_NAMES = ("thin", "texture", "transparent", "edge")
# Bumped whenever the field, rigs or file layout change what make_scene writes (scene.json
# "version"), so a cache of generated scenes can tell a stale one.
SCENE_VERSION = 3
MASK_THRESHOLDS = {"thin": 0.25, "texture": 0.5, "transparent": 0.1}
EDGE_RELATIVE_JUMP = 0.04


# --------------------------------------------------------------------------------------------
# Masks and image writing


def region_masks(parts: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pixel evaluation regions of one view.

    Args:
        parts: [H, W, P] per-part compositing weights (render_field(..., parts=True)["parts"]).
        depth: [H, W] gt depth.
    Returns:
        {"thin", "texture", "transparent", "edge"}: bool [H, W] each (see the module docstring).
    """
    parts = np.asarray(parts)
    depth = np.asarray(depth, np.float64)
    out = {
        "thin": parts[..., PART_NAMES.index("rod")] >= MASK_THRESHOLDS["thin"],
        "texture": parts[..., PART_NAMES.index("box")] >= MASK_THRESHOLDS["texture"],
        "transparent": parts[..., PART_NAMES.index("ellipsoid")] >= MASK_THRESHOLDS["transparent"],
    }
    jump = np.zeros_like(depth)
    dy = np.abs(np.diff(depth, axis=0))
    dx = np.abs(np.diff(depth, axis=1))
    jump[1:] = np.maximum(jump[1:], dy)
    jump[:-1] = np.maximum(jump[:-1], dy)
    jump[:, 1:] = np.maximum(jump[:, 1:], dx)
    jump[:, :-1] = np.maximum(jump[:, :-1], dx)
    # both sides of a discontinuity are marked (a 2-pixel band), no further dilation
    out["edge"] = jump > EDGE_RELATIVE_JUMP * np.maximum(depth, 1e-9)
    return out


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_png(path: Path, img: np.ndarray) -> None:
    """Write an [H, W, C] float image in [0, 1] (C = 3 or 4) as an 8-bit PNG with OpenImageIO."""
    import OpenImageIO as oiio

    data = np.ascontiguousarray(_to_uint8(img))
    h, w, c = data.shape
    spec = oiio.ImageSpec(w, h, c, "uint8")
    # Our alpha images hold straight colour; without this OIIO treats the buffer as premultiplied
    # and divides it by alpha on the way to the PNG.
    spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise SceneError(f"{path}: OpenImageIO cannot create a PNG writer ({oiio.geterror()})")
    try:
        if not out.open(str(path), spec) or not out.write_image(data):
            raise SceneError(f"{path}: writing the image failed ({out.geterror()})")
    finally:
        out.close()


# --------------------------------------------------------------------------------------------
# Dataset writer


def _render_view(field: AnalyticField, cam: Camera, near: float, far: float, n_samples: int,
                 background) -> dict[str, np.ndarray]:
    o, d = camera_rays(cam)
    res = render_field(field, torch.from_numpy(o), torch.from_numpy(d), near, far, n_samples,
                       background, parts=True)
    shape = (cam.height, cam.width)
    return {"rgb": res["rgb"].numpy().reshape(*shape, 3),
            "depth": res["depth"].numpy().reshape(shape).astype(np.float32),
            "opacity": res["opacity"].numpy().reshape(shape),
            "parts": res["parts"].numpy().reshape(*shape, -1)}


def _write_aux(out_dir: Path, stem: str, view: dict) -> tuple[str, str]:
    depth_rel, mask_rel = f"depth/{stem}.npy", f"masks/{stem}.npz"
    for rel in (depth_rel, mask_rel):
        (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
    np.save(out_dir / depth_rel, view["depth"])
    np.savez_compressed(out_dir / mask_rel, **region_masks(view["parts"], view["depth"]))
    return depth_rel, mask_rel


def make_scene(out_dir, rig: str = "forward", n_views: int = 30, width: int = 128,
               height: int = 96, seed: int = 0, n_samples: int = 1024,
               background: Sequence[float] = DEFAULT_BACKGROUND, threads: int | None = 1) -> dict:
    """Render the built-in scene with a rig and write it as an LLFF (forward) or Blender (orbit)
    dataset into out_dir (layout in the module docstring). Deterministic per seed.

    threads: torch intra-op threads while rendering (restored afterwards; None leaves torch's
    setting). The default is 1: the quadrature is many mid-sized ops, and on a busy 2-core machine
    two intra-op threads were measured 10x+ slower than one (spinning workers), while on an idle
    one they gain well under 2x.

    Returns the scene.json dictionary plus "out_dir" and "seconds" (generation time).
    """
    if rig not in RIGS:
        raise SceneError(f"make_scene: rig must be one of {RIGS}, got {rig!r}")
    if threads is not None and (int(threads) != threads or threads < 1):
        raise SceneError(f"make_scene: threads must be a positive integer or None, got {threads!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir())
                                                      and not (out_dir / "scene.json").is_file())):
        raise SceneError(f"{out_dir}: exists and is not a built-in scene folder; give a new or "
                         f"empty folder (an earlier scene there is replaced)")
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    # All or nothing: the scene is written into a temporary folder beside out_dir and renamed
    # over it only when every file is complete (a full disk or a kill leaves no partial scene).
    try:
        info = build_folder(out_dir, lambda tmp: _make_scene(tmp, rig, n_views, width, height,
                                                             seed, n_samples, background))
    finally:
        torch.set_num_threads(previous)
    return {**info, "out_dir": str(out_dir)}


# One view's render: {"rgb", "depth", "opacity", "parts"} numpy arrays (see _render_view).
RenderView = Callable[[Camera], dict]


def _make_scene(out_dir: Path, rig: str, n_views: int, width: int, height: int, seed: int,
                n_samples: int, background: Sequence[float]) -> dict:
    start = time.perf_counter()
    field = AnalyticField(rig, seed, background)
    near, far = RIG_BOUNDS[rig]
    cams = (forward_rig if rig == "forward" else orbit_rig)(n_views, width, height, seed)
    if int(n_samples) != n_samples or n_samples < 1:
        raise SceneError(f"make_scene: n_samples must be a positive integer, got {n_samples!r}")
    out_dir.mkdir(parents=True, exist_ok=True)  # only once the arguments are known to be good

    def render(cam: Camera) -> dict:
        return _render_view(field, cam, near, far, n_samples, field.background)

    if rig == "forward":
        views = _write_forward(out_dir, cams, render)
    else:
        views = _write_orbit(out_dir, cams, render, field.background, n_views, width)
    info = {"generator": "nerdf builtin", "version": SCENE_VERSION, "rig": rig, "seed": int(seed),
            "n_views": int(n_views),
            "width": int(width), "height": int(height), "near": near, "far": far,
            "background": list(field.background), "kind": "ndc" if rig == "forward" else "bounded",
            "n_samples": int(n_samples), "fov_x_deg": FOV_X_DEG,
            "up": [0.0, 1.0, 0.0] if rig == "forward" else [0.0, 0.0, 1.0], "views": views}
    with open(out_dir / "scene.json", "w") as f:
        json.dump(info, f, indent=2)
    return {**info, "out_dir": str(out_dir), "seconds": time.perf_counter() - start}


def _write_forward(out_dir: Path, cams: list[Camera], render: RenderView) -> list[dict]:
    """The LLFF layout: images/, depth/, masks/ and poses_bounds.npy; returns scene.json's views."""
    (out_dir / "images").mkdir(exist_ok=True)
    views, rows = [], []
    for cam in cams:
        view = render(cam)
        image_rel = f"images/{cam.name}.png"
        write_png(out_dir / image_rel, view["rgb"])
        depth_rel, mask_rel = _write_aux(out_dir, cam.name, view)
        lo, hi = np.percentile(view["depth"], [0.1, 99.9])
        rows.append(llff_row(cam.c2w, (cam.height, cam.width, cam.fx), (float(lo), float(hi))))
        views.append({"image": image_rel, "depth": depth_rel, "masks": mask_rel, "split": "all"})
    np.save(out_dir / "poses_bounds.npy", np.stack(rows))
    return views


def _write_orbit(out_dir: Path, cams: list[Camera], render: RenderView,
                 background: Sequence[float], n_views: int, width: int) -> list[dict]:
    """The Blender layout: the first two thirds of the views train, the rest test (and val, as
    copies); RGBA images, depth/, masks/ and transforms_<split>.json. Returns scene.json's views."""
    n_train = max(1, math.ceil(2 * n_views / 3)) if n_views > 1 else 1
    splits = {"train": list(range(n_train)), "test": list(range(n_train, n_views))}
    frames = {"train": [], "test": [], "val": []}
    views = []
    for split, ids in splits.items():
        (out_dir / split).mkdir(exist_ok=True)
        for j, i in enumerate(ids):
            cam = cams[i]
            view = render(cam)
            alpha = view["opacity"][..., None]
            bg = np.asarray(background)
            # straight colour: (composited - bg * (1 - a)) / a, so loaders can re-composite
            straight = np.where(alpha > 1e-6, (view["rgb"] - bg * (1.0 - alpha))
                                / np.maximum(alpha, 1e-6), 0.0)
            stem = f"{split}/r_{j}"
            write_png(out_dir / f"{stem}.png", np.concatenate([straight, alpha], -1))
            depth_rel, mask_rel = _write_aux(out_dir, stem, view)
            frames[split].append({"file_path": f"./{stem}",
                                  "transform_matrix": cam.c2w.tolist()})
            views.append({"image": f"{stem}.png", "depth": depth_rel, "masks": mask_rel,
                          "split": split})
    # val: copies of the test views (Blender datasets ship all three files)
    (out_dir / "val").mkdir(exist_ok=True)
    for j, frame in enumerate(frames["test"]):
        for rel in ("{}/r_%d.png", "depth/{}/r_%d.npy", "masks/{}/r_%d.npz"):
            dest = out_dir / (rel.format("val") % j)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(out_dir / (rel.format("test") % j), dest)
        frames["val"].append({"file_path": f"./val/r_{j}",
                              "transform_matrix": frame["transform_matrix"]})
    angle_x = 2.0 * math.atan(0.5 * width / cams[0].fx)
    for split in ("train", "val", "test"):
        with open(out_dir / f"transforms_{split}.json", "w") as f:
            json.dump({"camera_angle_x": angle_x, "frames": frames[split]}, f, indent=2)
    return views
