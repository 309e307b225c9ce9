"""TorchScript against dynamo (torch.onnx.export(dynamo=True)) on NeRDF students: export time,
graph size, rgb parity against torch, onnxruntime time.

    python -m nerdf.bench.exporter_compare [--rays 65536] [--threads 1] [--repeats 5]

Random-weight D4 W128 K8 students (the paper's encoding and the planes), a forward-facing NDC
scene; prints one JSON list (BENCHMARKS.md, issue 14).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
import onnxruntime as ort
import torch

from nerdf.export.parity import run_torch
from nerdf.export.rays import parity_rays
from nerdf.export.trace import EXPORTERS, GraphOutputs, trace_to_onnx
from nerdf.runtime.cameras import Camera
from nerdf.runtime.cli_common import add_threads
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.cpu import physical_cores
from nerdf.runtime.model import run_rays, session_options
from nerdf.runtime.timing import best_of
from nerdf.train.student import ENCODING_DEFAULTS, Student, StudentConfig


def forward_scene(width: int = 64, height: int = 48, focal: float = 60.0) -> SceneInfo:
    cam = Camera(np.eye(4), focal, focal, width / 2, height / 2, width, height)
    return SceneInfo(kind="ndc", near=1.0, far=8.0, background=[0.0, 0.0, 0.0],
                     ndc={"width": width, "height": height, "focal": focal, "near": 1.0},
                     default_camera=cam.to_dict(), pose_distribution={})


def compare(rays: int, threads: int, repeats: int) -> list[dict]:
    scene = forward_scene()
    rows = []
    for grid in ("none", "planes"):
        torch.manual_seed(0)
        student = Student(StudentConfig(depth=4, width=128, n_fourier=8, grid=grid,
                                        **ENCODING_DEFAULTS[grid]), scene).eval()
        o, d = parity_rays(scene, rays, seed=3)
        ref = run_torch(GraphOutputs(student).eval(), o, d)["rgb"]
        for exporter in EXPORTERS:
            t0 = time.perf_counter()
            model, name = trace_to_onnx(student, scene, exporter=exporter)
            export_s = time.perf_counter() - t0
            sess = ort.InferenceSession(model.SerializeToString(), session_options(threads),
                                        providers=["CPUExecutionProvider"])
            rgb = run_rays(sess, o, d, rays)["rgb"]
            rows.append({"student": "paper encoding" if grid == "none" else "planes",
                         "exporter": name, "export_s": round(export_s, 2),
                         "nodes": len(model.graph.node),
                         "rgb_parity_max_abs": float(np.abs(rgb - ref).max()),
                         "ms_per_rays": round(1e3 * best_of(lambda: run_rays(sess, o, d, rays),
                                                            repeats), 1),
                         "rays": rays, "threads": threads})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rays", type=int, default=65536, help="rays timed (default 65536)")
    add_threads(p, "onnxruntime threads")
    p.add_argument("--repeats", type=int, default=5, help="timed runs, best kept (default 5)")
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")  # the dynamo exporter's opset and torchvision notes
    args.threads = args.threads or physical_cores()
    torch.set_num_threads(args.threads)
    print(json.dumps(compare(args.rays, args.threads, args.repeats), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
