"""``nerdf-edge-bench``: frame rate on this CPU against quality, for the configurations an edge
box would ship, every point timed interleaved under the same conditions.

    nerdf-edge-bench DATA --teacher T -o OUT [--minutes 10] [--frame-size WxH] ...
    nerdf-edge-bench -o OUT [--scene builtin:forward] [--frame-size 504x378] [--steps 300] ...

DATA is a capture (the same vocabulary as nerdf-bench and nerdf-train: LLFF / Blender /
nerdfstudio folder) and T its teacher (nerdf-train teacher DATA); without DATA the built-in
scene's analytic field is the teacher.

Steps (each one a nerdf command run in this process and logged as typed, so any
figure can be made again by hand):
  1. the reference: the full-resolution student of the budget (--reference; default D4-W256 on a
     capture, the paper's D8-W256 on the built-in scene), fp32, one evaluation per pixel;
     the candidate: a smaller student (--small, default D2-W128) distilled the same way, for the
     same budget (--minutes each, or --steps);
  2. nerdf-train upsampler on the candidate for each factor of --upsample;
  3. nerdf-export of every model, fp32 and int8 (dynamic quantisation);
  4. the smallest factor's frame model refined by the candidate's per-ray model at
     REFINE_FRACTIONS of its pixels (nerdf-render --refine-with; runtime/refinement.py);
  5. PSNR on the held-out views, then FPS at --frame-size (default: the capture's own size,
     504x378 for the built-in scene) with --threads (default all physical cores), the models
     interleaved, best of --repeats;
  6. thread scaling (1 .. all physical cores) of the edge configuration and the reference,
     threads used on chunks of the frame (the runtime's default) and, as "T ops", splitting
     each operator (onnxruntime's intra-op threads);
  7. the reuse of a camera path (nerdf-render --reuse's FrameReuse) on the fastest
     configuration: speed-up and PSNR against its full renders.
Writes OUTDIR/edge.json: points, edge_fps (the fastest configuration within 1.0 dB of the
reference), edge_psnr_loss_db, the reuse figures, and the machine (CPU model and flags).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from nerdf.bench.cli import parse_size
from nerdf.bench.frontier import frame_factors
from nerdf.bench.sweep import frame_rays, measure_fps
from nerdf.bench.tables import markdown_table
from nerdf.runtime import cpu
from nerdf.runtime.cameras import Camera
from nerdf.runtime.cli_common import (
    add_debug,
    add_output,
    add_threads,
    add_version,
    parse_wxh,
    run_command,
)
from nerdf.runtime.files import write_text_atomic
from nerdf.runtime.metrics import psnr
from nerdf.runtime.model import DEFAULT_CHUNK, NerdfModel
from nerdf.runtime.refinement import FrameRefiner
from nerdf.runtime.reprojection import FrameReuse

PROG = "nerdf-edge-bench"
EDGE_LOSS_DB = 1.0
# Shares of the pixels of the x2 (smallest factor) frame rendered again by the per-ray model.
REFINE_FRACTIONS = (0.05, 0.1)


def _run(cmd: list[str], log) -> None:
    """Run one nerdf command in this process, as typed (logged so it can be run again by hand).

    Its report on stdout is dropped (edge.json holds what matters); its errors reach stderr
    through the command's own handler, and a failure stops the bench."""
    import contextlib
    import io

    from nerdf.export.cli import main as export_main
    from nerdf.train.cli_train import build_parser, dispatch

    def train_main(argv: list[str]) -> int:
        args = build_parser().parse_args(argv)
        return run_command("nerdf-train", lambda: dispatch(args), debug=False)

    log("$ " + " ".join(cmd))
    with contextlib.redirect_stdout(io.StringIO()):
        code = {"nerdf-train": train_main, "nerdf-export": export_main}[cmd[0]](cmd[1:])
    if code != 0:
        raise RuntimeError(f"{' '.join(cmd[:2])} failed (exit {code}; its error is above)")


def _held_out(spec: str, cache: Path, size: tuple[int, int], views: int | None):
    """The held-out cameras and images of the scene the students were trained on: ``views`` of
    them (None: all), evenly spaced over the test split (as nerdf-train --test-views keeps
    them)."""
    from nerdf.train.held_out import held_out_views
    from nerdf.train.scene_spec import BuiltinOptions, load_scene

    loaded = load_scene(spec, test_views=views, log=lambda m: None,
                        builtin_options=BuiltinOptions(cache, 30, size[0], size[1], 0))
    held = held_out_views(loaded.dataset, loaded.source)
    return held.cameras, held.images


def views_scored(args) -> int | None:
    """How many held-out views score the configurations: --views, else all of a capture's
    (None) and 2 of the built-in scene's (its frames are many and alike)."""
    if args.views is not None:
        return args.views
    return None if args.data else 2


def _sources(args, out: Path, size: tuple[int, int]) -> tuple[str, list[str], list[str]]:
    """(scene spec, the student's teacher flags, the upsampler's data flags) for a capture with
    its teacher or a built-in scene with its analytic field."""
    common = ["--cache", str(out / "cache"), "--scene-size", f"{size[0]}x{size[1]}"]
    if args.data:
        if not args.teacher:
            raise ValueError(f"{args.data}: a capture needs its teacher: --teacher T (a "
                             f"checkpoint from nerdf-train teacher {args.data})")
        if not Path(args.teacher).is_file():
            raise FileNotFoundError(f"--teacher {args.teacher}: no such file")
        return args.data, ["--teacher", args.teacher, "--data", args.data, *common], \
            ["--data", args.data, *common]
    if args.teacher:
        raise ValueError("--teacher goes with a capture: nerdf-edge-bench DATA --teacher T")
    return args.scene, ["--scene", args.scene, *common], ["--data", args.scene, *common]


def _frame_size(args) -> tuple[int, int]:
    """--frame-size, else the capture's own image size, else 504x378."""
    if args.frame_size:
        return parse_wxh(args.frame_size, "--frame-size")
    from nerdf.train import builtin

    if args.data and not builtin.is_builtin(args.data):
        from nerdf.train.dataset_summary import summary

        info = summary(args.data)
        return int(info["width"]), int(info["height"])
    return 504, 378


def _fps(models: dict[str, NerdfModel], cam: Camera, repeats: int) -> dict[str, float]:
    """FPS of whole frames of ``cam``, the models interleaved (bench.sweep.measure_fps)."""
    timing = measure_fps(models, frame_rays([cam]), repeats, DEFAULT_CHUNK)
    return {name: t["fps"] for name, t in timing.items()}


def _path(cam: Camera, frames: int = 24) -> list[Camera]:
    """A slow sideways drift with a little bob: what a viewer's path between two poses does."""
    out = []
    for k in range(frames):
        c2w = cam.c2w.copy()
        c2w[:3, 3] += c2w[:3, 0] * 0.004 * k + c2w[:3, 1] * 0.002 * math.sin(k / 4)
        out.append(Camera(c2w, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height))
    return out


def _train_candidates(out: Path, sizes: dict, factors: list[int], budget: list[str],
                      grid: list[str], teacher_flags: list[str], data_flags: list[str],
                      upsampler: list[str], threads: int, log,
                      small_flags: list[str] = ()) -> list[str]:
    """Distil the reference and the candidate (with ``small_flags`` besides) and fit the
    candidate's upsamplers; returns the stems of the checkpoints written (OUT/STEM.pt)."""
    for name, (depth, width) in sizes.items():
        extra = list(small_flags) if name == "small" else []
        _run(["nerdf-train", "student", *teacher_flags, "-o", str(out / f"{name}.pt"),
              "--depth", str(depth), "--width", str(width), *budget, *grid, *extra,
              "--batch", "1024", "--eval-every", "0", "--quiet", "--test-views", "2",
              "--threads", str(threads)], log)
    for f in factors:
        _run(["nerdf-train", "upsampler", str(out / "small.pt"), *data_flags,
              "-o", str(out / f"small_up{f}.pt"), "--upsample", str(f), "--frames", "12",
              *upsampler, "--quiet", "--test-views", "2", "--threads", str(threads)], log)
    return ["ref", "small"] + [f"small_up{f}" for f in factors]


def _export(out: Path, stems: list[str], log) -> None:
    """Export every checkpoint fp32 and int8 (OUT/STEM.onnx, OUT/STEM.int8.onnx); returns nothing."""
    for stem in stems:
        _run(["nerdf-export", str(out / f"{stem}.pt"), "--int8", "--no-bench"], log)


def _score(out: Path, stems: list[str], threads: int, cams: list[Camera],
           images: list) -> tuple[dict[str, NerdfModel], dict[str, dict]]:
    """(the opened models, their points: held-out PSNR, precision, upsample, FLOPs per pixel),
    both keyed STEM_PRECISION."""
    models, points = {}, {}
    for stem in stems:
        for precision, suffix in (("fp32", ".onnx"), ("int8", ".int8.onnx")):
            key = f"{stem}_{precision}"
            m = NerdfModel.open(out / f"{stem}{suffix}", threads=threads)
            models[key] = m
            score = float(np.mean([psnr(m.render_camera(c)["rgb"], img)
                                   for c, img in zip(cams, images)]))
            points[key] = {"psnr": score, "precision": precision, "upsample": m.upsample,
                           "model": stem, "flops_per_pixel": m.metadata.get(
                               "flops_per_pixel", m.metadata["flops_per_ray"])}
    return models, points


def _refined(models: dict[str, NerdfModel], points: dict[str, dict], factors: list[int],
             fractions: tuple[float, ...], cams: list[Camera], images: list) -> None:
    """Adds, for the smallest frame factor and each precision, the frame model refined by the
    candidate's per-ray model (runtime/refinement.py) at each of ``fractions``: models and points
    keyed small_upF_refineQ_PRECISION."""
    if not factors:
        return
    f = min(factors)
    for precision in ("fp32", "int8"):
        frame, ray = models[f"small_up{f}_{precision}"], models[f"small_{precision}"]
        for q in fractions:
            key = f"small_up{f}_refine{q:g}_{precision}"
            m = FrameRefiner(frame, ray, q)
            models[key] = m
            score = float(np.mean([psnr(m.render_camera(c)["rgb"], img)
                                   for c, img in zip(cams, images)]))
            flops = points[f"small_up{f}_{precision}"]["flops_per_pixel"] + \
                q * points[f"small_{precision}"]["flops_per_pixel"]
            points[key] = {"psnr": score, "precision": precision, "upsample": f,
                           "model": f"small_up{f}", "refine_fraction": q,
                           "flops_per_pixel": flops}


def _edge_config(points: dict[str, dict]) -> str:
    """The key of the fastest point within EDGE_LOSS_DB of the fp32 reference."""
    ref = points["ref_fp32"]
    within = {k: p for k, p in points.items() if p["psnr"] >= ref["psnr"] - EDGE_LOSS_DB}
    return max(within, key=lambda k: within[k]["fps"])


def _thread_scaling(models: dict[str, NerdfModel], keys: tuple[str, ...], cam: Camera,
                    repeats: int) -> dict[str, dict[str, float]]:
    """{key: {"T": FPS, "T ops": FPS}} for T = 1 .. all physical cores: threads on chunks of the
    frame, and (T > 1) the same threads splitting each operator instead."""
    scaling = {}
    for key in keys:
        scaling[key] = {}
        for t in range(1, cpu.physical_cores() + 1):
            m = _reopened(models[key], threads=t)
            scaling[key][str(t)] = _fps({key: m}, cam, repeats)[key]
            if t > 1:
                m = _reopened(models[key], threads=t, parallel="ops")
                scaling[key][f"{t} ops"] = _fps({key: m}, cam, repeats)[key]
    return scaling


def _reopened(model, **session):
    """The same configuration with new onnxruntime sessions (``session``: NerdfModel.open's
    threads / parallel): a refined frame model reopens both of its models."""
    if isinstance(model, FrameRefiner):
        return FrameRefiner(NerdfModel.open(model.frame_model.path, **session),
                            NerdfModel.open(model.ray_model.path, **session), model.fraction)
    return NerdfModel.open(model.path, **session)


def _reuse_figures(models: dict[str, NerdfModel], points: dict[str, dict], cam: Camera) -> dict:
    """The reuse figures (model, frames, speed-up, evaluated fraction, PSNR against the full
    renders) of FrameReuse on a path from ``cam``, for the fastest per-ray model (frame models
    render every frame whole)."""
    per_ray = [k for k, p in points.items() if p["upsample"] == 1]
    reuse_key = max(per_ray, key=lambda k: points[k]["fps"])
    model = models[reuse_key]
    path = _path(cam)
    t0 = time.perf_counter()
    full = [model.render_camera(c)["rgb"] for c in path]
    t_full = time.perf_counter() - t0
    reuse = FrameReuse(model)
    t0 = time.perf_counter()
    reused = [reuse.render(c)["rgb"] for c in path]
    t_reuse = time.perf_counter() - t0
    vs_full = [psnr(a, b) for a, b in zip(reused, full)]
    return {"model": reuse_key, "frames": len(path), "speedup": t_full / t_reuse,
            "evaluated_fraction": reuse.stats.evaluated_fraction,
            "psnr_vs_full_mean": float(np.mean(vs_full[1:])),
            "psnr_vs_full_min": float(np.min(vs_full))}


def run(args, log=lambda m: print(m, file=sys.stderr)) -> dict:
    """Train, export, score and time every configuration; returns the figures written to
    OUT/edge.json."""
    out = Path(args.output)
    w, h = _frame_size(args)
    spec, teacher_flags, data_flags = _sources(args, out, (w, h))
    threads = args.threads or cpu.physical_cores()
    reference = args.reference or ("4x256" if args.data else "8x256")
    sizes = {"ref": parse_size(reference, "--reference"),
             "small": parse_size(args.small, "--small")}
    factors = frame_factors(args.upsample, "--upsample")
    if args.minutes is not None and not args.minutes > 0:
        raise ValueError(f"--minutes must be > 0, got {args.minutes}")
    budget = ["--minutes", str(args.minutes)] if args.minutes else ["--steps", str(args.steps)]
    grid = ["--grid", args.grid] if args.grid else []
    grid += shlex.split(args.student_args or "")
    upsampler = ["--steps", str(args.upsampler_steps), *shlex.split(args.upsampler_args or "")]
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    stems = _train_candidates(out, sizes, factors, budget, grid, teacher_flags, data_flags,
                              upsampler, threads, log, shlex.split(args.small_args or ""))
    _export(out, stems, log)

    cams, images = _held_out(spec, out / "cache", (w, h), views_scored(args))
    models, points = _score(out, stems, threads, cams, images)
    _refined(models, points, factors, REFINE_FRACTIONS, cams, images)
    frame_cam = cams[0].resized(w, h)
    fps = _fps(models, frame_cam, args.repeats)
    for key, value in fps.items():
        points[key]["fps"] = value
    ref = points["ref_fp32"]
    best = _edge_config(points)
    scaling = _thread_scaling(models, (best, "ref_fp32"), frame_cam, args.repeats)
    reuse = _reuse_figures(models, points, frame_cam)
    result = {
        "scene": spec, "teacher": args.teacher or spec, "frame": f"{w}x{h}",
        "threads": threads, "budget": {"minutes": args.minutes} if args.minutes else
        {"steps": args.steps}, "sizes": {"reference": reference, "small": args.small},
        "points": points, "reference": "ref_fp32", "held_out_views": len(cams),
        "ratios": {"edge_fps": points[best]["fps"], "edge_config": best,
                   "edge_psnr_loss_db": ref["psnr"] - points[best]["psnr"],
                   "reference_fps": ref["fps"], "edge_speedup": points[best]["fps"] / ref["fps"]},
        "thread_scaling_fps": scaling,
        "reuse": reuse,
        "machine": {**cpu.describe(), "onnxruntime": __import__("onnxruntime").__version__},
        "minutes": (time.perf_counter() - start) / 60,
    }
    write_text_atomic(out / "edge.json", json.dumps(result, indent=1) + "\n")
    return result


def format_table(result: dict) -> str:
    points = sorted(result["points"].items(), key=lambda kv: kv[1]["fps"])
    lines = markdown_table(["config", "upsample", "precision", "PSNR (dB)",
                            f"FPS at {result['frame']}, {result['threads']} threads"],
                           [[key, p["upsample"], p["precision"], f"{p['psnr']:.2f}",
                             f"{p['fps']:.2f}"] for key, p in points])
    r, u = result["ratios"], result["reuse"]
    lines.append(f"edge_fps {r['edge_fps']:.2f} ({r['edge_config']}, "
                 f"{r['edge_psnr_loss_db']:+.2f} dB below the reference; "
                 f"{r['edge_speedup']:.1f}x its {r['reference_fps']:.2f} FPS)")
    lines.append(f"reuse on a {u['frames']}-frame path ({u['model']}): {u['speedup']:.2f}x, "
                 f"{u['evaluated_fraction']:.1%} of pixels evaluated, "
                 f"{u['psnr_vs_full_mean']:.1f} dB mean vs the full renders")
    for key, row in result["thread_scaling_fps"].items():
        lines.append(f"threads -> FPS ({key}): " + ", ".join(f"{t}: {v:.2f}" for t, v in row.items()))
    m = result["machine"]
    flags = ", ".join(k for k, v in m["cpu_flags"].items() if v) or "none"
    lines.append(f"machine: {m['cpu_model']} ({flags}), {m['physical_cores']} cores")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=" ".join(
        __doc__.split("\n\n")[0].replace("``", "").split()))
    add_version(p)
    p.add_argument("data", nargs="?", default=None,
                   help="capture folder (LLFF / Blender / nerfstudio) with --teacher; without "
                        "it, --scene's built-in scene")
    p.add_argument("--teacher", default=None,
                   help="the capture's teacher checkpoint (nerdf-train teacher DATA)")
    add_output(p, "output folder (edge.json, models)", required=True)
    p.add_argument("--scene", default="builtin:forward", help="built-in scene (default forward)")
    p.add_argument("--frame-size", default=None,
                   help="frame WxH (default: the capture's own size; 504x378 built-in)")
    p.add_argument("--steps", type=int, default=300, help="distillation steps per student")
    p.add_argument("--minutes", type=float, default=None,
                   help="distillation minutes per student instead of --steps (equal time)")
    p.add_argument("--reference", default=None,
                   help="full-resolution reference student DxW (default 4x256 on a capture, "
                        "8x256 built-in)")
    p.add_argument("--grid", default=None, choices=["auto", "none", "planes", "vm"],
                   help="the students' feature grid (default: nerdf-train's, auto)")
    p.add_argument("--student-args", default=None,
                   help="more nerdf-train student flags for both students, one string (e.g. "
                        "\"--points 64 --vm-surface-points 2\")")
    p.add_argument("--small-args", default=None,
                   help="more nerdf-train student flags for the candidate only, one string "
                        "(the reference keeps the default recipe), e.g. \"--vm-colour slabs\" "
                        "with --upsampler-args \"--shading-slabs 8\"")
    p.add_argument("--upsampler-steps", type=int, default=300, help="upsampler steps")
    p.add_argument("--upsampler-args", default=None,
                   help="more nerdf-train upsampler flags, one string (e.g. \"--texture 8 "
                        "--photos 24\")")
    p.add_argument("--small", default="2x128", help="candidate student DxW (default 2x128)")
    p.add_argument("--upsample", default="2,4,6,8", help="upsampling factors of the candidate")
    p.add_argument("--views", type=int, default=None,
                   help="held-out views scored, evenly spaced (default: all of a capture's, "
                        "2 of the built-in scene's; on horns a frame model's loss is 1.2 dB on "
                        "all 8 views and 0.5 on 2, BENCHMARKS.md issue 24)")
    add_threads(p)
    p.add_argument("--repeats", type=int, default=3, help="timed repeats, best of (default 3)")
    add_debug(p)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:
        return int(stop.code or 0)

    def body() -> int:
        print(format_table(run(args)))
        return 0
    return run_command(PROG, body, debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
