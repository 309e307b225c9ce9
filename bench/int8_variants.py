"""int8 weight variants of one exported graph against its fp32 self, on this CPU:

    python -m nerdf.bench.int8_variants scene.onnx [--rays 16384] [--threads 1,2] [--repeats 4]

onnxruntime's dynamic quantisation of the MLP MatMuls with signed weights in the reduced 7-bit
range (what nerdf-export ships), the full 8-bit range per tensor and per channel, and unsigned
weights; speed-up over fp32 (interleaved, best of --repeats) and mean |rgb - rgb_fp32| on the
same rays. It answers what ``--precision auto`` cannot yet choose between (BENCHMARKS.md, issue 15).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from nerdf.export.precision import gemm_to_matmul
from nerdf.runtime import cpu
from nerdf.runtime.cli_common import add_threads
from nerdf.runtime.model import session_options
from nerdf.runtime.timing import interleaved_best_of


def variants(src: Path, folder: Path) -> dict[str, Path]:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.load(str(src))
    del model.metadata_props[:]
    names = gemm_to_matmul(model)
    paths = {"fp32": folder / "fp32.onnx"}
    onnx.save(model, str(paths["fp32"]))
    logging.getLogger().setLevel(logging.ERROR)
    for label, weight, reduce, per_channel in (
            ("s8_7bit", QuantType.QInt8, True, False), ("s8_full", QuantType.QInt8, False, False),
            ("s8_full_per_channel", QuantType.QInt8, False, True),
            ("u8", QuantType.QUInt8, False, False)):
        paths[label] = folder / f"{label}.onnx"
        quantize_dynamic(model, str(paths[label]), op_types_to_quantize=["MatMul"],
                         per_channel=per_channel, weight_type=weight, reduce_range=reduce,
                         nodes_to_quantize=names)
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", type=Path, help="an exported per-ray nerdf model (.onnx)")
    p.add_argument("--rays", type=int, default=16384)
    add_threads(p, "onnxruntime threads", many=True)
    p.add_argument("--repeats", type=int, default=4)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    o = np.zeros((args.rays, 3), np.float32)
    d = np.concatenate([rng.uniform(-0.4, 0.4, (args.rays, 2)), -np.ones((args.rays, 1))],
                       1).astype(np.float32)
    feed = {"rays_o": o, "rays_d": d}
    result = {"model": str(args.model), "rays": args.rays, **cpu.describe(), "threads": {}}
    with tempfile.TemporaryDirectory() as tmp:
        paths = variants(args.model, Path(tmp))
        for threads in args.threads or [cpu.physical_cores()]:
            sess = {k: ort.InferenceSession(str(v), session_options(threads),
                                            providers=["CPUExecutionProvider"])
                    for k, v in paths.items()}
            ref = sess["fp32"].run(["rgb"], feed)[0]
            best = interleaved_best_of(
                {k: (lambda s=s: s.run(["rgb"], feed)) for k, s in sess.items()}, args.repeats)
            result["threads"][threads] = {
                k: {"speedup": best["fp32"] / best[k],
                    "rgb_mean_abs": float(np.abs(s.run(["rgb"], feed)[0] - ref).mean())}
                for k, s in sess.items()}
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
