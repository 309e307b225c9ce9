"""Which model ``nerdf-pipeline`` ships: the most accurate one that renders ``--target-fps``.

    candidates = the full-resolution student, and frame models made from it (one network
                 evaluation per f x f pixels, train/upsampler.py) for each factor f; a
                 slab-colour student's frame models shade every pixel with its block's K
                 slabs of largest weight (shading_slabs)
    for each:    export (parity-checked), PSNR on held-out views through onnxruntime, FPS at
                 the target frame size on this CPU, all timed interleaved (bench.sweep)
    shipped    = among those at most max_loss_db under the full-resolution student, the highest
                 PSNR at >= target FPS; the fastest of them when none reaches it.

The choice is on the PSNR/FPS frontier by construction: a candidate both faster and more
accurate than it would also be allowed and reach the target, and would have been chosen.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np

DEFAULT_FACTORS = (2, 4)


def frame_factors(text: str, option: str) -> list[int]:
    """"2,4" -> [2, 4] (sorted, once each); "none" or "" -> []. ValueError naming ``option``
    for anything but upsampling factors (train/upsampler.FACTORS, 2 and up)."""
    from nerdf.train.upsampler import FACTORS

    if text.strip().lower() in ("", "none"):
        return []
    try:
        factors = sorted({int(f) for f in text.split(",") if f.strip()})
    except ValueError:
        raise ValueError(f"{option} must be factors like 2,4 or none, got {text!r}") from None
    bad = [f for f in factors if f not in FACTORS[1:]]
    if bad:
        raise ValueError(f"{option}: {bad} not among {', '.join(map(str, FACTORS[1:]))}")
    return factors


def pick(points: dict[str, dict[str, float]], target_fps: float,
         max_loss_db: float = math.inf, reference: str = "full") -> tuple[str, str]:
    """(name, rule) of the point to ship among {name: {"psnr", "fps"}}.

    Among the points at most ``max_loss_db`` below ``reference`` (when it is among them): the
    most accurate at or above ``target_fps``; when none reaches it, the fastest.
    """
    if not points:
        raise ValueError("no candidate to choose from")
    floor = points[reference]["psnr"] - max_loss_db if reference in points else -math.inf
    allowed = {k: p for k, p in points.items() if p["psnr"] >= floor or k == reference}
    fast = {k: p for k, p in allowed.items() if p["fps"] >= target_fps}
    within = "" if math.isinf(max_loss_db) else f" within {max_loss_db:g} dB of {reference}"
    if fast:
        return max(fast, key=lambda k: (fast[k]["psnr"], fast[k]["fps"])), \
            f"the most accurate at >= {target_fps:g} FPS{within}"
    return max(allowed, key=lambda k: allowed[k]["fps"]), \
        f"none reaches {target_fps:g} FPS{within}: the fastest"


def choose_shipped(student_path: Path, full_onnx: Path, train_cameras: list, held_out,
                   rig: str, out: Path, target_fps: float, target_size: tuple[int, int],
                   threads: int | None, factors=DEFAULT_FACTORS, max_loss_db: float = 1.0,
                   upsampler_steps: int = 300, shading_slabs: int = 0,
                   score_views: int = 4, repeats: int = 3, seed: int = 0,
                   log: Callable[[str], None] = lambda m: None) -> dict[str, Any]:
    """Make the frame-model candidates, measure them beside ``full_onnx`` and copy the chosen
    graph over ``full_onnx`` (the full-resolution graph stays as ``<stem>_full.onnx``).

    Args:
        student_path: the full-resolution student checkpoint; full_onnx its exported graph.
        held_out: HeldOut (cameras, images) scored on (the first ``score_views``).
        rig: "forward" or "orbit" (the poses the upsampler's training frames are drawn from).
        target_size: (width, height) of the frames the FPS is measured at.
        shading_slabs: frame models of a slab-colour student shade their pixels with this many
            slabs (train/upsampler.slab_shading; 0: plain frame models).
    Returns:
        {"target_fps", "target_size", "rule", "shipped", "candidates": {name: {...}}} where
        each candidate has psnr, fps, upsample and file.
    """
    from nerdf.bench.sweep import frame_rays, measure_fps
    from nerdf.export.onnx_export import export_student
    from nerdf.runtime.metrics import psnr
    from nerdf.runtime.model import DEFAULT_CHUNK, NerdfModel
    from nerdf.train.checkpoint import build_checkpoint, save_checkpoint
    from nerdf.train.distill import HeldOut, load_student
    from nerdf.train.upsampler import UpsamplerConfig, train_upsampler

    if not target_fps > 0 or not math.isfinite(target_fps):
        raise ValueError(f"--target-fps must be a positive number, got {target_fps}")
    cams = list(held_out.cameras)[:score_views]
    images = list(held_out.images)[:score_views]
    files = {"full": full_onnx.with_name(full_onnx.stem + "_full.onnx")}
    shutil.copyfile(full_onnx, files["full"])
    for f in factors:
        student, ckpt = load_student(student_path)
        log(f"   frame model x{f}: upsampler, {upsampler_steps} steps")
        train_upsampler(student, train_cameras, rig,
                        UpsamplerConfig(factor=f, frames=12, steps=upsampler_steps, seed=seed,
                                        shading_slabs=shading_slabs))
        frame_ckpt = out / f"student_x{f}.pt"
        save_checkpoint(frame_ckpt, build_checkpoint(
            "student", {"type": "student", **student.config.to_dict()}, student.scene.to_dict(),
            student.state_dict(), step=ckpt.get("step", 0), metrics=ckpt.get("metrics", {})))
        files[f"x{f}"] = out / f"scene_x{f}.onnx"
        export_student(student, files[f"x{f}"], held_out_rays=HeldOut(cams, images), bench=False)

    models = {name: NerdfModel.open(path, threads=threads) for name, path in files.items()}
    points: dict[str, dict[str, Any]] = {}
    for name, model in models.items():
        score = float(np.mean([psnr(model.render_camera(c)["rgb"], img)
                               for c, img in zip(cams, images)]))
        points[name] = {"psnr": score, "upsample": int(model.upsample),
                        "shading_slabs": int(model.metadata.get("upsample", {})
                                             .get("shading_slabs", 0)),
                        "file": files[name].name}
    frame_cam = cams[0].resized(*target_size)
    timing = measure_fps(models, frame_rays([frame_cam]), repeats, DEFAULT_CHUNK)
    for name, t in timing.items():
        points[name]["fps"] = float(t["fps"])
    shipped, rule = pick(points, target_fps, max_loss_db)
    if shipped != "full":
        shutil.copyfile(files[shipped], full_onnx)
    return {"target_fps": float(target_fps), "target_size": list(target_size),
            "max_loss_db": float(max_loss_db), "rule": rule,
            "shipped": shipped, "threads": threads, "score_views": len(cams),
            "candidates": points}
