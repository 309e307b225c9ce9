"""Frames per second of exported models side by side, timed interleaved (bench.sweep.measure_fps).

    python -m nerdf.bench.fps_compare A.onnx B.onnx[:ops|chunks] ... [--frame-size 504x378]
                                      [--threads 2] [--repeats 5]

Each model renders its own default camera at --frame-size (the first model's camera for all,
so every model renders the same rays); ``:ops`` / ``:chunks`` after a path picks how its threads
are used (runtime.model.PARALLEL_CHOICES; default auto). Prints one JSON line per model and the
machine (CPU model and flags), the figures BENCHMARKS.md quotes for A/B graph changes.
"""

from __future__ import annotations

import argparse
import json

from nerdf.bench.sweep import frame_rays, measure_fps
from nerdf.runtime import cpu
from nerdf.runtime.cli_common import add_debug, add_threads, add_version, parse_wxh, run_command
from nerdf.runtime.model import DEFAULT_CHUNK, PARALLEL_CHOICES, NerdfModel

PROG = "python -m nerdf.bench.fps_compare"


def _spec(text: str) -> tuple[str, str]:
    path, _, parallel = text.partition(":")
    parallel = parallel or "auto"
    if parallel not in PARALLEL_CHOICES:
        raise ValueError(f"{text}: after ':' comes one of {', '.join(PARALLEL_CHOICES)}")
    return path, parallel


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_version(p)
    p.add_argument("models", nargs="+", help="exported .onnx files, each optionally :ops or "
                                             ":chunks")
    p.add_argument("--frame-size", default="504x378", help="frame WxH (default 504x378)")
    add_threads(p)
    p.add_argument("--repeats", type=int, default=5, help="timed repeats, best of (default 5)")
    add_debug(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        w, h = parse_wxh(args.frame_size, "--frame-size")
        threads = args.threads or cpu.physical_cores()
        models = {}
        for text in args.models:
            path, parallel = _spec(text)
            models[text] = NerdfModel.open(path, threads=threads, parallel=parallel)
        first = next(iter(models.values()))
        cam = first.default_camera
        if cam is None:
            from nerdf.export.rays import scene_camera
            cam = scene_camera(first.scene)
        timing = measure_fps(models, frame_rays([cam.resized(w, h)]), args.repeats,
                             DEFAULT_CHUNK)
        for name, t in timing.items():
            print(json.dumps({"model": name, "fps": round(t["fps"], 3), "frame": f"{w}x{h}",
                              "threads": threads, "workers": models[name].workers}))
        print(json.dumps({"machine": cpu.describe()}))
        return 0
    return run_command(PROG, body, debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
