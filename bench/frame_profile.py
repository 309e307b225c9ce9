"""Where one frame's time goes in an exported graph, node by node: onnxruntime's profiler on
frames rendered the way nerdf-render renders them (a frame model's bands, a ray model's chunks).

    python -m nerdf.bench.frame_profile scene.onnx [--frame-size 504x378] [--threads 2] [--frames 3] [--top 15]

Prints JSON. The kernel time of a frame is split in two parts:

    student = the nodes of the student's own evaluation: in the exported graph they sit under
              the export wrapper's ``/module/`` scope (export/trace.py), one evaluation per ray,
              or per f x f block of a frame model
    frame   = everything else: a frame model's pixel work (the pixels' slab shading,
              train/upsampler.slab_shading, and the upsampler's convolutions)

each with its op types (ms a frame), and the slowest nodes overall. bench/profiling.py splits a
ray graph into encoding / MLP / rendering instead; this one takes any graph nerdf-render can
open, frame models included.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import onnxruntime as ort

from nerdf.bench.profiling import _trace_events
from nerdf.runtime import cpu
from nerdf.runtime.cli_common import add_debug, add_threads, add_version, parse_wxh, run_command
from nerdf.runtime.model import NerdfModel, session_options

PROG = "python -m nerdf.bench.frame_profile"
STUDENT_SCOPE = "/module/"   # export/trace.py's wrapper holds the student as ``module``


def part_of(node: str) -> str:
    """"student" for a node of the student's evaluation, "frame" for the frame's own work."""
    return "student" if STUDENT_SCOPE in node else "frame"


def profile_frames(model_path: str | Path, frame_size: tuple[int, int], threads: int = 1,
                   frames: int = 3, top: int = 15) -> dict[str, Any]:
    """Profile ``frames`` renders of the model's default camera (or its scene's) at
    ``frame_size`` after one warm-up render, whose events are dropped (the trace's model_run
    events delimit the calls; every render makes the same number) -> {"kernel_ms", "parts":
    {part: {"ms", "share", "nodes", "by_op"}}, "top_nodes", ...}, milliseconds a frame."""
    if frames < 1 or top < 1:
        raise ValueError(f"--frames and --top must be >= 1, got {frames} and {top}")
    model = NerdfModel.open(model_path, threads=threads, parallel="ops")
    cam = model.default_camera
    if cam is None:
        from nerdf.export.rays import scene_camera
        cam = scene_camera(model.scene)
    cam = cam.resized(*frame_size)
    with tempfile.TemporaryDirectory(prefix="nerdf_frame_profile_") as tmp:
        opts = session_options(threads)
        opts.enable_profiling = True
        opts.profile_file_prefix = os.path.join(tmp, "ort")
        model.session = ort.InferenceSession(str(model_path), opts,
                                             providers=["CPUExecutionProvider"])
        for _ in range(1 + frames):
            model.render_camera(cam)
        events = _trace_events(model.session.end_profiling())
    runs = sorted((e for e in events if e.get("name") == "model_run"), key=lambda e: e["ts"])
    calls = len(runs) // (1 + frames)
    if calls < 1:
        raise ValueError(f"{model_path}: the profiler recorded no model_run")
    begin = runs[calls]["ts"]   # the first profiled frame's first call
    per_node: dict[str, float] = collections.defaultdict(float)
    ops: dict[str, str] = {}
    for e in events:
        name = e.get("name", "")
        if e.get("cat") != "Node" or not name.endswith("_kernel_time") or e["ts"] < begin:
            continue
        node = name[:-len("_kernel_time")]
        per_node[node] += float(e["dur"]) / 1000.0 / frames
        ops[node] = e.get("args", {}).get("op_name", "?")
    total = sum(per_node.values())
    parts: dict[str, dict[str, Any]] = {}
    for part in ("student", "frame"):
        nodes = {n: ms for n, ms in per_node.items() if part_of(n) == part}
        by_op: dict[str, float] = collections.defaultdict(float)
        for n, ms in nodes.items():
            by_op[ops[n]] += ms
        part_ms = sum(nodes.values())
        parts[part] = {"ms": round(part_ms, 3), "share": part_ms / total if total else None,
                       "nodes": len(nodes),
                       "by_op": {op: round(ms, 3) for op, ms in
                                 sorted(by_op.items(), key=lambda kv: -kv[1])}}
    slowest = sorted(per_node.items(), key=lambda kv: -kv[1])[:top]
    return {"model": str(model_path), "frame": f"{frame_size[0]}x{frame_size[1]}",
            "threads": int(threads), "frames": int(frames), "calls_per_frame": calls,
            "upsample": int(model.upsample), "kernel_ms": round(total, 3), "parts": parts,
            "top_nodes": [{"node": n, "op": ops[n], "part": part_of(n), "ms": round(ms, 3),
                           "share": ms / total if total else None} for n, ms in slowest],
            "rule": f"student = nodes under {STUDENT_SCOPE} (the student's evaluation); frame = "
                    "the rest; ms a frame of summed kernel time",
            "machine": cpu.describe()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_version(p)
    p.add_argument("model", type=Path, help="an exported nerdf graph (ray or frame model)")
    p.add_argument("--frame-size", default="504x378", help="frame WxH (default 504x378)")
    p.add_argument("--frames", type=int, default=3, help="profiled frames (default 3)")
    p.add_argument("--top", type=int, default=15, help="slowest nodes listed (default 15)")
    add_threads(p, "onnxruntime intra-op threads", default=1)
    add_debug(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        size = parse_wxh(args.frame_size, "--frame-size")
        print(json.dumps(profile_frames(args.model, size, args.threads, args.frames,
                                        args.top), indent=2))
        return 0
    return run_command(PROG, body, debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
