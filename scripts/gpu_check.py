#!/usr/bin/env python
"""GPU check: render one model with the CUDA (and TensorRT, when present) provider, compare with
the CPU provider and record FPS. Run it on a machine with a GPU and onnxruntime-gpu:

    pip install -e ".[train,gpu]"          # onnxruntime-gpu replaces the CPU wheel's providers
    python scripts/gpu_check.py [MODEL.onnx] [--frame-size 504x378] [--out gpu_check.json]

Without MODEL it distils nothing: it exports a randomly initialised paper-size student
(D=8, W=384, K=12) on an NDC scene, which is enough for parity and speed. Exit 1 when a
requested GPU provider is not really active or parity exceeds 1e-3 (fp32 on GPU uses TF32-free
cuBLAS by default; the bound leaves room for reduction order).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from nerdf.runtime.cli_common import parse_wxh
from nerdf.runtime.files import write_text_atomic


def default_model(folder: Path) -> Path:
    from nerdf.export.onnx_export import export_student
    from nerdf.runtime.contract import SceneInfo
    from nerdf.train.student import Student, StudentConfig

    scene = SceneInfo(kind="ndc", near=1.0, far=10.0, background=[1.0, 1.0, 1.0],
                      ndc={"width": 504, "height": 378, "focal": 421.1, "near": 1.0},
                      default_camera={"camera_to_world": np.eye(4).tolist(), "fx": 421.1,
                                      "fy": 421.1, "cx": 252.0, "cy": 189.0, "width": 504,
                                      "height": 378})
    path = folder / "paper_size.onnx"
    export_student(Student(StudentConfig(), scene), path, bench=False)
    return path


def timed_render(model, cam, repeats: int = 3) -> tuple[dict, float]:
    from nerdf.runtime.timing import best_of

    out = model.render_camera(cam, chunk=65536)  # warm-up (TensorRT builds its engine here)
    return out, 1.0 / best_of(lambda: model.render_camera(cam, chunk=65536), repeats, warmup=0)


def main() -> int:
    import onnxruntime as ort

    from nerdf.runtime.model import NerdfModel, ProviderError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", nargs="?", type=Path)
    p.add_argument("--frame-size", default="504x378")
    p.add_argument("--out", type=Path, default=Path("gpu_check.json"))
    args = p.parse_args()
    w, h = parse_wxh(args.frame_size, "--frame-size")
    report: dict = {"available_providers": ort.get_available_providers(), "size": [w, h]}
    with tempfile.TemporaryDirectory() as tmp:
        path = args.model or default_model(Path(tmp))
        cpu = NerdfModel.open(path, provider="cpu")
        cam = cpu.default_camera.resized(w, h)
        ref, report["cpu_fps"] = timed_render(cpu, cam)
        ok = True
        for provider in ("cuda", "tensorrt"):
            try:
                model = NerdfModel.open(path, provider=provider)
            except ProviderError as err:
                report[provider] = {"status": "unavailable", "reason": str(err)}
                ok = ok and provider == "tensorrt"  # TensorRT is optional, CUDA is the check
                continue
            out, fps = timed_render(model, cam)
            err = float(np.abs(out["rgb"] - ref["rgb"]).max())
            report[provider] = {"status": "ok", "providers": model.providers, "fps": fps,
                                "rgb_max_abs_vs_cpu": err, "speedup_vs_cpu": fps / report["cpu_fps"]}
            ok = ok and err <= 1e-3
    write_text_atomic(args.out, json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
