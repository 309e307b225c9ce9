"""Running an exported graph beside the module it came from, and the parity check between them.

``cpu_session`` / ``run_session`` run the graph in onnxruntime (CPU, ORT_ENABLE_ALL: what users
run), ``run_torch`` the module in PyTorch eager; ``output_errors`` compares the two. The export
writes a file only when the graph reproduces PyTorch to PARITY_TOL in rgb on random rays of the
scene's frustum and on the held-out views (``parity_views``, ``check_parity``).
"""

from __future__ import annotations

import collections
import math
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from nerdf.export.errors import ExportError
from nerdf.export.rays import (
    PARITY_RAYS,
    graph_inputs,
    parity_rays,
    training_like_cameras,
    upsample_factor,
)
from nerdf.runtime import contract
from nerdf.runtime.cameras import Camera, camera_rays
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.model import run_rays, session_options
from nerdf.runtime.upsampling import frame_rays

PARITY_TOL = 1e-4        # fp32 max |rgb_onnx - rgb_torch| allowed (DESIGN section 3)
EVAL_CHUNK = 16384       # rays per onnxruntime / PyTorch call


def cpu_session(model: str | Path | bytes, threads: int | None = None) -> ort.InferenceSession:
    src = str(model) if isinstance(model, (str, Path)) else model
    return ort.InferenceSession(src, session_options(threads), providers=["CPUExecutionProvider"])


def run_session(sess: ort.InferenceSession, o: np.ndarray, d: np.ndarray, chunk: int = EVAL_CHUNK
                ) -> dict[str, np.ndarray]:
    """rgb [M,3], depth [M], opacity [M] from an ORT session, chunked (runtime.model.run_rays);
    a frame model's low-resolution rays [h, w, 3] in one call (frames [fh, fw, ...])."""
    if o.ndim == 3:
        values = sess.run(list(contract.OUTPUTS), {"rays_o": np.ascontiguousarray(o, np.float32),
                                                   "rays_d": np.ascontiguousarray(d, np.float32)})
        return dict(zip(contract.OUTPUTS, values))
    return run_rays(sess, np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32),
                    chunk)


@torch.inference_mode()
def run_torch(module: nn.Module, o: np.ndarray, d: np.ndarray, chunk: int = EVAL_CHUNK
              ) -> dict[str, np.ndarray]:
    """The same three outputs from PyTorch eager, float32, chunked (frames in one call)."""
    if o.ndim == 3:
        outs = module(torch.from_numpy(np.ascontiguousarray(o)), torch.from_numpy(np.ascontiguousarray(d)))
        return {name: v.float().numpy() for name, v in zip(contract.OUTPUTS, outs)}
    parts = collections.defaultdict(list)
    for i in range(0, o.shape[0], chunk):
        rgb, depth, opacity = module(torch.from_numpy(o[i:i + chunk]), torch.from_numpy(d[i:i + chunk]))
        for name, value in zip(contract.OUTPUTS, (rgb, depth, opacity)):
            parts[name].append(value.float().numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}


def output_errors(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """Max/mean |a - b| of rgb, max |a - b| of opacity, max relative error of depth."""
    for name in contract.OUTPUTS:
        if not np.all(np.isfinite(a[name])):
            return {"rgb_max_abs": math.inf, "rgb_mean_abs": math.inf, "nonfinite": name}
    rgb = np.abs(a["rgb"] - b["rgb"])
    depth_rel = np.abs(a["depth"] - b["depth"]) / np.maximum(np.abs(b["depth"]), 1e-6)
    return {
        "rgb_max_abs": float(rgb.max(initial=0.0)),
        "rgb_mean_abs": float(rgb.mean()) if rgb.size else 0.0,
        "opacity_max_abs": float(np.abs(a["opacity"] - b["opacity"]).max(initial=0.0)),
        "depth_max_rel": float(depth_rel.max(initial=0.0)),
    }


def held_out_views(held_out: Any, module: nn.Module | None = None) -> list[dict]:
    """Normalise held-out input into views {name, rays_o, rays_d, shape, image}.

    Accepts None, a (rays_o, rays_d) pair of [M, 3] arrays/tensors, a list of Camera, or an
    object with ``.cameras`` (and optionally ``.images`` [V, H, W, 3]) such as distill.HeldOut.
    """
    if held_out is None:
        return []
    if isinstance(held_out, tuple) and len(held_out) == 2 and not isinstance(held_out[0], Camera):
        o, d = (np.asarray(x.detach().cpu() if torch.is_tensor(x) else x, np.float32) for x in held_out)
        if o.ndim != 2 or o.shape[1:] != (3,) or o.shape != d.shape:
            raise ExportError(f"held-out rays must be two [M, 3] arrays, got {o.shape} and {d.shape}")
        if module is not None and upsample_factor(module) > 1:
            raise ExportError("a frame model (upsample > 1) is checked on cameras, not on rays")
        return [{"name": "held-out rays", "rays_o": o, "rays_d": d, "shape": (o.shape[0],),
                 "image": None}]
    cameras = getattr(held_out, "cameras", held_out)
    images = getattr(held_out, "images", None)
    views = []
    for i, cam in enumerate(cameras):
        if not isinstance(cam, Camera):
            raise ExportError(f"held-out view {i} is not a Camera ({type(cam).__name__})")
        o, d = graph_inputs(module, cam) if module is not None else camera_rays(cam)
        image = None if images is None else np.asarray(images[i], np.float32)
        views.append({"name": cam.name or f"view {i}", "rays_o": o, "rays_d": d,
                      "shape": (cam.height, cam.width), "image": image})
    return views


def parity_views(module: nn.Module, scene: SceneInfo, n_rays: int = PARITY_RAYS, seed: int = 0,
                 held_out: Any = None) -> list[dict]:
    """The views parity is checked on: ``n_rays`` random rays of the scene's frustum (a frame
    model: four random frames of cameras spread like the training poses), then the held-out
    views (held_out_views)."""
    factor = upsample_factor(module)
    if factor > 1:
        views = [{"name": f"random frame {i}", "image": None,
                  **dict(zip(("rays_o", "rays_d"),
                             frame_rays(cam.resized(12 * factor, 9 * factor), factor)))}
                 for i, cam in enumerate(training_like_cameras(scene, n=4, seed=seed))]
    else:
        o, d = parity_rays(scene, n_rays, seed)
        views = [{"name": "random", "rays_o": o, "rays_d": d, "shape": (o.shape[0],),
                  "image": None}]
    return views + held_out_views(held_out, module)


def check_parity(wrapped: nn.Module, sess: ort.InferenceSession, views: list[dict],
                 tolerance: float, where: Path | str) -> tuple[dict[str, Any], float, list]:
    """Render every view with PyTorch (``wrapped``: trace.GraphOutputs) and the graph.

    Returns (parity: for "random" and "held_out" the errors of the worst view and its ray count,
    the worst rgb error, renders: [(view, torch outputs, graph outputs)], which the precision
    steps score their candidates on). Raises ExportError when the worst exceeds ``tolerance``.
    """
    parity: dict[str, Any] = {}
    renders = []
    for view in views:
        ref = run_torch(wrapped, view["rays_o"], view["rays_d"])
        got = run_session(sess, view["rays_o"], view["rays_d"])
        renders.append((view, ref, got))
        err = output_errors(got, ref)
        key = "random" if view["name"].startswith("random") else "held_out"
        prev = parity.get(key)
        if prev is None or err["rgb_max_abs"] > prev["rgb_max_abs"]:
            parity[key] = {**err, "rays": int(np.prod(view["rays_o"].shape[:-1]))}
    worst = max(p["rgb_max_abs"] for p in parity.values())
    if not worst <= tolerance:
        raise ExportError(f"{where}: ONNX/PyTorch rgb parity {worst:.3g} exceeds "
                          f"{tolerance:g} ({parity}); nothing written")
    return parity, worst, renders
