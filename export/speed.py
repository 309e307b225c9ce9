"""How fast exported files run on this machine: ``time_rays`` (microseconds a ray, which the
precision choice compares) and ``benchmark`` (frames per second against PyTorch eager, for the
export report). Candidates are timed interleaved (runtime.timing.interleaved_best_of), so they
share the machine's load.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from nerdf.export.parity import EVAL_CHUNK, cpu_session, run_session, run_torch
from nerdf.export.rays import graph_inputs, scene_camera, upsample_factor
from nerdf.export.trace import GraphOutputs
from nerdf.runtime import cpu
from nerdf.runtime.cameras import camera_rays
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.timing import interleaved_best_of
from nerdf.runtime.upsampling import frame_rays

BENCH_SIZE = (128, 96)           # the frame benchmark renders (width, height)
PRECISION_TIMING_RAYS = 16384    # rays time_rays (the precision choice) evaluates


def time_rays(paths: dict[str, Path], scene: SceneInfo, n_rays: int = PRECISION_TIMING_RAYS,
              repeats: int = 5, threads: int | None = None, module: nn.Module | None = None
              ) -> dict[str, float]:
    """Microseconds per network evaluation of each model file on the same camera rays,
    interleaved (each round times every file once, so they share the machine's load), best of
    ``repeats``. A frame model (``module`` with an upsampler) runs one low-resolution frame."""
    side = int(math.ceil(math.sqrt(n_rays)))
    factor = upsample_factor(module) if module is not None else 1
    if factor > 1:
        o, d = frame_rays(scene_camera(scene).resized(side * factor, side * factor), factor)
        n_rays = side * side
    else:
        o, d = camera_rays(scene_camera(scene).resized(side, side))
        o, d = o[:n_rays], d[:n_rays]
    threads = threads or cpu.physical_cores()
    runners = {name: (lambda s=cpu_session(p, threads): run_session(s, o, d))
               for name, p in paths.items()}
    # One warm-up call each first: arena growth, weight packing.
    best = interleaved_best_of(runners, repeats, warmup=1)
    return {name: t * 1e6 / n_rays for name, t in best.items()}


def benchmark(model_paths: dict[str, Path], module: nn.Module | None, scene: SceneInfo,
              size: tuple[int, int] = BENCH_SIZE, repeats: int = 3, threads: int | None = None,
              chunk: int = EVAL_CHUNK) -> dict[str, float]:
    """Frames per second for one ``size`` frame of the default camera: each ORT model (CPU,
    ORT_ENABLE_ALL) and PyTorch eager, interleaved in one run so they share the machine's load.
    Best of ``repeats``."""
    cam = scene_camera(scene).resized(*size)
    o, d = graph_inputs(module, cam) if module is not None else camera_rays(cam)
    runners = {name: (lambda s=cpu_session(p, threads): run_session(s, o, d, chunk))
               for name, p in model_paths.items()}
    if module is not None:
        wrapped = GraphOutputs(module).eval()
        runners["torch_eager"] = lambda: run_torch(wrapped, o, d, chunk)
    # One warm-up call each first: allocations, arena growth, oneDNN/MLAS packing.
    best = interleaved_best_of(runners, repeats, warmup=1)
    out = {f"fps_{name}": 1.0 / t for name, t in best.items()}
    if module is not None:
        for name in model_paths:
            out[f"speedup_{name}_vs_torch"] = best["torch_eager"] / best[name]
    out["frame"] = f"{size[0]}x{size[1]}"
    out["torch_threads"] = torch.get_num_threads()
    return out
