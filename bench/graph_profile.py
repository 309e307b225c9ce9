#!/usr/bin/env python
"""Stage breakdown of an exported NeRDF graph against PyTorch eager, on one frame.

    python -m nerdf.bench.graph_profile [--depth 8 --width 384 --K 12] [--frame-size 504x378] [--threads 1]

Builds a random-weight student of that size for a forward-facing NDC scene (speed
does not depend on the weights), exports it with nerdf-export's exporter, and prints
export.profiling.stage_breakdown as JSON: encoding / MLP / rendering shares of onnxruntime's
kernel time (with the op types inside each stage), the MLP's GFLOP/s against a GEMM ceiling
measured in the same run, and onnxruntime against PyTorch eager on the same rays, interleaved.
"""

import argparse
import json
import tempfile
from pathlib import Path

import torch

from nerdf.bench.profiling import stage_breakdown
from nerdf.export.onnx_export import export_student
from nerdf.export.rays import scene_camera
from nerdf.runtime.cameras import camera_rays
from nerdf.runtime.cli_common import add_threads, parse_wxh
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.cpu import physical_cores
from nerdf.train.student import Student, StudentConfig

# A forward-facing NDC scene at 504x378 (LLFF-like); only the camera and the NDC set-up matter.
SCENE = SceneInfo(kind="ndc", near=1.0, far=10.0, background=[1.0, 1.0, 1.0],
                  ndc={"width": 504, "height": 378, "focal": 421.1, "near": 1.0})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--K", type=int, default=12)
    p.add_argument("--frame-size", default="504x378")
    add_threads(p, "onnxruntime threads")
    p.add_argument("--chunk", type=int, default=8192)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    w, h = parse_wxh(args.frame_size, "--frame-size")
    torch.manual_seed(0)
    args.threads = args.threads or physical_cores()
    torch.set_num_threads(args.threads)
    student = Student(StudentConfig(depth=args.depth, width=args.width, n_fourier=args.K),
                      SCENE).eval()
    o, d = camera_rays(scene_camera(SCENE).resized(w, h))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "student.onnx"
        export_student(student, path, bench=False)
        out = stage_breakdown(path, student, o.reshape(-1, 3), d.reshape(-1, 3), args.threads,
                              args.chunk, args.repeats)
    out.pop("top_nodes", None)
    shares = {k: round(v["share"], 4) for k, v in out["stages"].items()}
    out["summary"] = {"model": f"D{args.depth}-W{args.width}-K{args.K}", "frame": args.frame_size,
                      "threads": args.threads, "shares": shares,
                      "overhead_share": round(shares["encoding"] + shares["rendering"], 4),
                      "mlp_vs_gemm_ceiling": out.get("mlp_vs_gemm_ceiling"),
                      "onnx_vs_torch_eager": out.get("onnx_vs_torch_eager")}
    print(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
