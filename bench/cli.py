"""``nerdf-bench``: speed against accuracy of every method, the paper's ablations, the suites.

The command line: parses and checks every option, then runs the speed/accuracy sweep
(bench/sweep.py; its budgets as SweepSettings, the rest as SweepOptions), the paper's ablations
(--ablations), the stability suite (--suite stability) or the training chart (--suite training).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from nerdf.bench import sweep
from nerdf.bench.methods import DEFAULT_SIZE, PROG, QUICK_SIZE, BenchError, SweepSettings
from nerdf.bench.sweep import SweepOptions, log
from nerdf.runtime.cli_common import (
    add_debug,
    add_output,
    add_renamed,
    add_threads,
    add_version,
    parse_wxh,
    run_command,
)

# --------------------------------------------------------------------------- arguments


def _ints(text: str, option: str) -> list[int]:
    try:
        values = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise BenchError(f"{option} must be comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise BenchError(f"{option} must list positive integers, got {text!r}")
    return values


def parse_size(text: str, option: str = "--frame-size") -> tuple[int, int]:
    """'504x378' -> (504, 378)."""
    try:
        w, h = parse_wxh(text, option)
    except ValueError as err:
        raise BenchError(str(err)) from None
    if w < 1 or h < 1:
        raise BenchError(f"{option} must be positive, got {text!r}")
    return w, h


def _add_suite_options(p: argparse.ArgumentParser) -> None:
    """The options of --suite training and --suite stability, each in its own help group."""
    train = p.add_argument_group("--suite training")
    train.add_argument("--student-size", default=None,
                       help="DxW of both students (default 4x256, --quick 2x32)")
    train.add_argument("--student-grid", choices=("none", "planes", "vm"), default=None,
                       help="the students' features (default vm with a grid teacher, else planes)")
    stab = p.add_argument_group("--suite stability")
    stab.add_argument("--seeds", type=int, default=None, help="seeds per case (default 3)")
    stab.add_argument("--sparse", default=None, help="training-view counts of the sparse cases "
                      "(default 5,10,20)")
    stab.add_argument("--factors", default=None, help="extrapolation distances in training pose "
                      "spreads (default 0,1,1.25,1.5,2,3,4,6,8)")
    stab.add_argument("--real", action="append", default=None, metavar="DATA",
                      help="a real capture to score too (repeatable), e.g. llff_beer_360")
    stab.add_argument("--resume", action="store_true", help="keep the finished runs of an "
                      "interrupted suite in OUTDIR (runs.jsonl; same options only); with "
                      "--suite training, finished students in OUTDIR (nerdf.pt, nelf.pt of the "
                      "same size and grid) are kept, e.g. two run side by side with nerdf-train")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_version(p)
    p.add_argument("data", nargs="?", help="dataset folder (LLFF / Blender / nerfstudio)")
    p.add_argument("--scene", help="builtin:forward or builtin:orbit (distilled from the exact "
                   "analytic field)")
    add_output(p, "output folder", required=True)
    p.add_argument("--suite", choices=("speed", "stability", "training"), default="speed",
                   help="speed: PSNR against FPS of every method (default); stability: where "
                   "view synthesis breaks (bench/stability.py; DATA is then a real capture "
                   "scored alongside the built-in cases); training: held-out PSNR against "
                   "CPU-minutes for teacher, NeRDF and NeLF (bench/training_chart.py)")
    _add_suite_options(p)
    p.add_argument("--quick", action="store_true",
                   help="tiny sweep and budgets (the test suite's mode): two sizes per method, "
                   f"few steps, a {QUICK_SIZE} frame, small planes")
    p.add_argument("--no-planes", action="store_true",
                   help="skip the students on learned tri-plane features (NeRDF+planes, "
                   "NeLF+planes): the paper's encoding only")
    p.add_argument("--no-nerf-teacher", action="store_true",
                   help="no NeRF teacher point: none is trained here nor exported (on a real "
                   "capture a briefly trained NeRF teacher is a few dB and takes tens of CPU-minutes "
                   "to score at full resolution)")
    p.add_argument("--no-vm", action="store_true",
                   help="with a grid --teacher, skip the students on its own tables (NeRDF+vm, "
                   "NeLF+vm: train/teacher_features.py), which are added by default")
    p.add_argument("--upsample", default=None,
                   help="frame models of the right-sized NeRDF to add, as upsampling factors "
                        "(default 2,4; --quick 2; 'none' for none): nerdf-train upsampler, "
                        "fp32 and int8")
    add_threads(p, "threads for torch and onnxruntime alike")
    p.add_argument("--frame-size", default=None, help=f"FPS frame WxH (default {DEFAULT_SIZE})")
    add_renamed(p, "--size", "--frame-size")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, default=None, help="distillation steps per model")
    budget.add_argument("--minutes", type=float, default=None, help="distillation minutes per model")
    p.add_argument("--batch", type=int, default=None, help="distillation rays per step")
    p.add_argument("--bank-max-uses", type=int, default=4,
                   help="distillation: the ray bank hands each teacher ray out at most this "
                   "often (1 = fresh rays every step)")
    p.add_argument("--ablations", action="store_true",
                   help="instead of the sweep: the paper's ablations (Tables 5-7: heads, OVS, "
                   "VDC, K, encoding) at --ablation-size, into bench.json and bench.md (the "
                   "paper's encoding, no planes)")
    p.add_argument("--ablation-size", default=None,
                   help="DxW of the ablation students (default 4x128, --quick 2x16)")
    p.add_argument("--depths", default=None, help="student depths (default 4,8)")
    p.add_argument("--widths", default=None, help="student widths (default 128,256,384)")
    p.add_argument("--Ks", dest="ks", default=None, help="NeRDF Fourier K values (default 8,12)")
    p.add_argument("--teacher", default=None,
                   help="teacher checkpoint: a NeRF teacher is benchmarked as is (else one is "
                   "trained briefly); a grid teacher is tried for export. For DATA it is also "
                   "the distillation teacher")
    p.add_argument("--teacher-size", default=None,
                   help="DxW of the NeRF teacher trained here (default 8x256, --quick 2x32)")
    p.add_argument("--teacher-steps", type=int, default=None,
                   help="NeRF teacher training steps (default: the per-model budget)")
    p.add_argument("--teacher-minutes", type=float, default=None,
                   help="NeRF teacher training minutes (default: the per-model budget)")
    p.add_argument("--teacher-fps-rays", type=int, default=8192,
                   help="teachers are timed on at most this many rays of a frame, extrapolated "
                   "to the whole frame (default 8192; 0 = the whole frame)")
    p.add_argument("--fps-rays", type=int, default=0,
                   help="students likewise (default 0 = the whole frame)")
    p.add_argument("--fps-frames", type=int, default=None, help="frames timed (default 2)")
    p.add_argument("--repeats", type=int, default=None, help="best of N (default 3)")
    p.add_argument("--eval-views", type=int, default=None,
                   help="held-out views scored (default: all test views)")
    p.add_argument("--chunk", type=int, default=8192, help="rays per onnxruntime call (students)")
    p.add_argument("--teacher-chunk", type=int, default=1024,
                   help="rays per onnxruntime call (teachers: 192-256 samples per ray)")
    p.add_argument("--cache", type=Path, default=Path("runs") / "scenes",
                   help="where built-in scenes are generated (default runs/scenes)")
    p.add_argument("--scene-views", type=int, default=None, help="built-in views (default 30, "
                   "--quick 10)")
    p.add_argument("--scene-size", default=None, help="built-in WxH (default 128x96, --quick 32x24)")
    p.add_argument("--factor", type=int, default=None, help="image downscale factor (LLFF)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    add_debug(p)
    return p


def settings_from_args(args) -> SweepSettings:
    """Resolve defaults (full or --quick) into SweepSettings, checking every option."""
    if bool(args.data) == bool(args.scene):
        raise BenchError("give a dataset folder or --scene builtin:forward|orbit (exactly one)")
    q = args.quick
    s: dict[str, Any] = {
        "quick": q,
        "planes": not getattr(args, "no_planes", False),
        "vm": not getattr(args, "no_vm", False),
        "nerf_teacher": not getattr(args, "no_nerf_teacher", False),
        "size": parse_size(args.frame_size or (QUICK_SIZE if q else DEFAULT_SIZE)),
        "depths": _ints(args.depths or ("2" if q else "4,8"), "--depths"),
        "widths": _ints(args.widths or ("16,32" if q else "128,256,384"), "--widths"),
        "ks": _ints(args.ks or ("4" if q else "8,12"), "--Ks"),
        "steps": args.steps, "minutes": args.minutes,
        "batch": args.batch or (256 if q else 2048),
        "teacher_size": parse_size(args.teacher_size or ("2x32" if q else "8x256"),
                                   "--teacher-size"),
        "fps_frames": args.fps_frames or (1 if q else 2),
        "repeats": args.repeats or (2 if q else 3),
        "scene_views": args.scene_views or (10 if q else 30),
        "scene_size": parse_size(args.scene_size or ("32x24" if q else "128x96"), "--scene-size"),
        "gemm_rows": 4096 if q else 65536,
        "bank_max_uses": args.bank_max_uses,
        "ablation_size": parse_size(args.ablation_size or ("2x16" if q else "4x128"),
                                    "--ablation-size"),
        "upsample": tuple(_ints(args.upsample, "--upsample")) if args.upsample not in (None, "", "none")
        else (() if args.upsample == "none" else ((2,) if q else (2, 4))),
        "upsampler_steps": 5 if q else 300,
        "upsampler_frames": 2 if q else 12,
        "seed": args.seed,
    }
    if any(f not in (2, 3, 4, 6, 8) for f in s["upsample"]):
        raise BenchError(f"--upsample factors must be among 2,3,4,6,8, got {args.upsample!r}")
    if s["steps"] is None and s["minutes"] is None:
        s["steps"] = 25 if q else 2000
    if s["steps"] is not None and s["steps"] < 1:
        raise BenchError(f"--steps must be >= 1, got {s['steps']}")
    if s["minutes"] is not None and not s["minutes"] > 0:
        raise BenchError(f"--minutes must be > 0, got {s['minutes']}")
    s["teacher_steps"], s["teacher_minutes"] = args.teacher_steps, args.teacher_minutes
    if s["teacher_steps"] is None and s["teacher_minutes"] is None:
        s["teacher_steps"], s["teacher_minutes"] = s["steps"], s["minutes"]
    if not 1 <= s["bank_max_uses"] <= 1000:
        raise BenchError(f"--bank-max-uses must be in 1..1000, got {s['bank_max_uses']}")
    for key in ("fps_frames", "repeats", "batch", "scene_views"):
        if s[key] < 1:
            raise BenchError(f"--{key.replace('_', '-')} must be >= 1, got {s[key]}")
    for key in ("chunk", "teacher_chunk"):
        if getattr(args, key) < 1:
            raise BenchError(f"--{key.replace('_', '-')} must be >= 1")
    if args.threads is not None and args.threads < 1:
        raise BenchError(f"--threads must be >= 1, got {args.threads}")
    return SweepSettings(**s)


def sweep_options(args) -> SweepOptions:
    """The sweep's options other than its budgets (settings_from_args checks them)."""
    return SweepOptions(
        output=args.output,
        command=" ".join([PROG, *(sys.argv[1:] if args.argv is None else args.argv)]),
        data=args.data, scene=args.scene, factor=args.factor, cache=args.cache,
        eval_views=args.eval_views, teacher=args.teacher, ablations=args.ablations,
        threads=args.threads, chunk=args.chunk, teacher_chunk=args.teacher_chunk,
        fps_rays=args.fps_rays, teacher_fps_rays=args.teacher_fps_rays)


def run(args) -> int:
    if args.suite == "stability":
        from nerdf.bench.stability import run_stability

        return run_stability(args, log)
    if args.suite == "training":
        from nerdf.bench.training_chart import run_training

        return run_training(args, log)
    settings = settings_from_args(args)
    return sweep.run(sweep_options(args), settings)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = argv
    return run_command(PROG, lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
