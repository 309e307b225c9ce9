"""``nerdf-bench``: speed against accuracy of every method, in one run, on one machine.

    nerdf-bench [DATA | --scene builtin:forward] -o OUTDIR [--quick] [--threads N]
                [--frame-size 504x378] [--steps N | --minutes M] [--teacher teacher.pt] ...

With the same threads and frame size for everything it
1. distils NeRDF students (head fourier) at every depth x width x K of the sweep and NeLF
   students (head rgb) at the same depth x width, on the paper's encoding, and the same two heads
   on learned tri-plane features at the path points (NeRDF+planes, NeLF+planes; train/
   feature_grid.py; skipped with --no-planes), exports each to ONNX (parity-checked), scores it
   on the held-out views rendered through onnxruntime (PSNR, SSIM at the dataset's resolution) and
   times it (FPS: onnxruntime CPU on held-out cameras resized to --frame-size; the model's time on the
   frame's rays, ray generation excluded, best of --repeats, mean over --fps-frames frames);
2. does the same for the NeRF-MLP teacher (trained briefly here, or --teacher) exported with its
   64 coarse samples only and with 64 + 128, and tries the grid teacher (reported as not exported
   when its graph does not export);
3. profiles the reference NeRDF (the sweep's size closest to the paper's D=8, W=384, K=12) with
   onnxruntime's profiler (encoding / MLP / rendering shares, MLP GFLOP/s against a fp32 GEMM
   ceiling measured in the same run, PyTorch eager on the same rays), and measures its int8 copy
   and, when installed, the OpenVINO execution provider;
4. writes OUTDIR/bench.json, bench.md and psnr_vs_fps.png, and prints the ratios (among them
   planes against the paper's encoding at equal D, W, K: PSNR gain and FPS ratio).

The right-sized model is the cheapest NeRDF (FLOPs per ray) within 0.5 dB of the best NeRDF (the
paper's encoding). --ablations reproduces the paper's tables, on the paper's encoding only.
Progress goes to stderr; the ratios go to stdout at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import logging
import math
import os
import platform
import re
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nerdf.runtime.cli_common import add_renamed, add_version, run_command
from nerdf.train.student import ENCODING_DEFAULTS

PROG = "nerdf-bench"
DEFAULT_SIZE = "504x378"
QUICK_SIZE = "64x48"
RIGHT_SIZE_TOL_DB = 0.5
PAPER_DEFAULT = (8, 384, 12)          # D, W, K of the paper's NeRDF
RATIO_KEYS = ("onnx_vs_torch_eager", "overhead_share", "mlp_vs_gemm_ceiling",
              "nerdf_vs_teacher_speedup", "int8_speedup", "int8_psnr_loss",
              "nerdf_minus_nelf_db_at_equal_fps", "planes_minus_paper_db_at_equal_size",
              "planes_vs_paper_fps_at_equal_size")
POINT_KEYS = ("method", "size", "depth", "width", "K", "params", "mb", "flops_per_ray", "psnr",
              "ssim", "fps")


@dataclass(frozen=True)
class GridSpec:
    """A student's learned tri-plane encoding (StudentConfig's grid fields, train/feature_grid.py):
    ``levels`` levels of three [channels, r, r] planes, r = res * 2^level, at ``n_points`` path
    points, fed to the MLP beside the paper's encoding of ``encoding`` only (the points' own
    positional encoding is replaced by the planes, as recommended)."""

    res: int = 64
    levels: int = 2
    channels: int = 8
    combine: str = "sum"
    lr_scale: float = 50.0
    n_points: int = ENCODING_DEFAULTS["planes"]["n_points"]
    encoding: str = ENCODING_DEFAULTS["planes"]["encoding"]

    def student_fields(self) -> dict[str, Any]:
        return {"grid": "planes", "grid_res": self.res, "grid_levels": self.levels,
                "grid_channels": self.channels, "grid_combine": self.combine,
                "grid_lr_scale": self.lr_scale, "n_points": self.n_points,
                "encoding": self.encoding}

    def describe(self) -> str:
        res = "/".join(f"{self.res * 2 ** lv}" for lv in range(self.levels))
        return (f"{self.encoding} + planes ({self.combine}) r {res}, C {self.channels}, "
                f"N {self.n_points}")


GRID_FULL = GridSpec()
GRID_QUICK = GridSpec(res=8, levels=2, channels=4)  # --quick: a few thousand texels


@dataclass(frozen=True)
class Method:
    """One curve of the sweep: a student head on an encoding.

    name: the label in bench.json, the table and the chart; head: StudentConfig.head ("fourier":
    the distribution head, "rgb": the NeLF light field); grid: None for the paper's encoding, else
    the tri-plane features; baseline: the method with the same head on the paper's encoding (the
    equal-size comparison), None for the paper's methods themselves."""

    name: str
    head: str
    grid: GridSpec | None = None
    baseline: str | None = None

    @property
    def uses_k(self) -> bool:
        return self.head == "fourier"

    def config(self, depth: int, width: int, k: int | None = None):
        from nerdf.train.student import StudentConfig

        fields: dict[str, Any] = {"head": self.head, "depth": depth, "width": width}
        if self.uses_k and k is not None:
            fields["n_fourier"] = k
        if self.grid is not None:
            fields.update(self.grid.student_fields())
        return StudentConfig(**fields)

    def label(self, cfg) -> str:
        return size_label(cfg.depth, cfg.width, cfg.n_fourier if self.uses_k else None)

    def stem(self, cfg) -> str:
        """File stem of the student's checkpoint and graph (nerdf_D4-W256-K8, nerdf_planes_...)."""
        return f"{self.name.lower().replace('+', '_')}_{self.label(cfg)}"

    def encoding(self, cfg) -> str:
        if self.grid is None:
            return f"{cfg.encoding}, N {cfg.n_points} (paper)"
        return self.grid.describe()


NERDF = Method("NeRDF", "fourier")
NELF = Method("NeLF", "rgb")
PAPER_METHODS = (NERDF, NELF)
NERDF_PLANES_NAME, NELF_PLANES_NAME = "NeRDF+planes", "NeLF+planes"


def planes_methods(grid: GridSpec = GRID_FULL) -> tuple[Method, Method]:
    """NeRDF and NeLF on the tri-plane encoding ``grid``."""
    return (Method(NERDF_PLANES_NAME, "fourier", grid, baseline=NERDF.name),
            Method(NELF_PLANES_NAME, "rgb", grid, baseline=NELF.name))


def sweep_methods(settings: dict) -> list[Method]:
    """The methods of the speed sweep: the paper's two, then (unless --no-planes) the planes."""
    methods = list(PAPER_METHODS)
    if settings.get("planes", True):
        methods += planes_methods(GRID_QUICK if settings.get("quick") else GRID_FULL)
    return methods


def sweep_configs(settings: dict) -> list[tuple[Method, Any]]:
    """(method, StudentConfig) of every student of the sweep: each method at every depth x width
    (x K for the fourier head), in method order."""
    return [(m, m.config(d, w, k)) for m in sweep_methods(settings)
            for d in settings["depths"] for w in settings["widths"]
            for k in (settings["ks"] if m.uses_k else [None])]

_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class BenchError(ValueError):
    """Bad arguments or inputs to nerdf-bench; the message names the option or file."""


_START = time.monotonic()


def _log(msg: str) -> None:
    print(f"[{PROG} {time.monotonic() - _START:6.0f}s] {msg}", file=sys.stderr, flush=True)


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
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise BenchError(f"{option} must look like 504x378, got {text!r}") from None
    if w < 1 or h < 1:
        raise BenchError(f"{option} must be positive, got {text!r}")
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_version(p)
    p.add_argument("data", nargs="?", help="dataset folder (LLFF / Blender / nerfstudio)")
    p.add_argument("--scene", help="builtin:forward or builtin:orbit (distilled from the exact "
                   "analytic field)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    p.add_argument("--suite", choices=("speed", "stability"), default="speed",
                   help="speed: PSNR against FPS of every method (default); stability: where "
                   "view synthesis breaks (export/stability.py; DATA is then a real capture "
                   "scored alongside the built-in cases)")
    stab = p.add_argument_group("--suite stability")
    stab.add_argument("--seeds", type=int, default=None, help="seeds per case (default 3)")
    stab.add_argument("--sparse", default=None, help="training-view counts of the sparse cases "
                      "(default 5,10,20)")
    stab.add_argument("--factors", default=None, help="extrapolation distances in training pose "
                      "spreads (default 0,1,1.25,1.5,2,3,4,6,8)")
    stab.add_argument("--real", action="append", default=None, metavar="DATA",
                      help="a real capture to score too (repeatable), e.g. llff_beer_360")
    stab.add_argument("--resume", action="store_true", help="keep the finished runs of an "
                      "interrupted suite in OUTDIR (runs.jsonl; same options only)")
    p.add_argument("--quick", action="store_true",
                   help="tiny sweep and budgets (the test suite's mode): two sizes per method, "
                   f"few steps, a {QUICK_SIZE} frame, small planes")
    p.add_argument("--no-planes", action="store_true",
                   help="skip the students on learned tri-plane features (NeRDF+planes, "
                   "NeLF+planes): the paper's encoding only")
    p.add_argument("--threads", type=int, default=None,
                   help="threads for torch and onnxruntime alike (default: torch's default)")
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
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def settings_from_args(args) -> dict[str, Any]:
    """Resolve defaults (full or --quick) into one plain dict, checking every option."""
    if bool(args.data) == bool(args.scene):
        raise BenchError("give a dataset folder or --scene builtin:forward|orbit (exactly one)")
    q = args.quick
    s: dict[str, Any] = {
        "quick": q,
        "planes": not getattr(args, "no_planes", False),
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
    }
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
    return s


# --------------------------------------------------------------------------- measuring


def size_label(depth: int, width: int, k: int | None = None) -> str:
    return f"D{depth}-W{width}" + (f"-K{k}" if k else "")


def evaluate_model(model, cameras: list, images: np.ndarray, chunk: int) -> dict[str, Any]:
    """PSNR / SSIM of a NerdfModel's renders of held-out cameras (onnxruntime) against images."""
    from nerdf.train.evaluation import psnr, ssim

    per_view = []
    for cam, image in zip(cameras, images):
        rgb = model.render_camera(cam, chunk=chunk)["rgb"]
        per_view.append({"psnr": psnr(rgb, image), "ssim": ssim(rgb, image)})
    return {"psnr": float(np.mean([v["psnr"] for v in per_view])),
            "ssim": float(np.mean([v["ssim"] for v in per_view])), "per_view": per_view}


def frame_rays(cameras: list, max_rays: int = 0) -> list[dict[str, Any]]:
    """Each camera's rays (float32 [n, 3]); with max_rays, an evenly strided subset of them and the
    frame's full ray count, so a time can be extrapolated to the whole frame."""
    from nerdf.runtime.cameras import camera_rays

    frames = []
    for cam in cameras:
        o, d = camera_rays(cam)
        total = o.shape[0]
        if max_rays and total > max_rays:
            idx = np.linspace(0, total - 1, int(max_rays)).astype(np.int64)
            o, d = o[idx], d[idx]
        frames.append({"rays_o": np.ascontiguousarray(o, np.float32),
                       "rays_d": np.ascontiguousarray(d, np.float32), "total": int(total)})
    return frames


def measure_fps(models: dict[str, Any], frames: list[dict], repeats: int, chunk: int
                ) -> dict[str, dict[str, Any]]:
    """Frames per second of each NerdfModel on the same frames, interleaved so the models share the
    machine's load: per frame one warm-up chunk, then best of ``repeats``; frame time scaled from
    the rays timed to the frame's rays; FPS = 1 / mean frame time."""
    seconds: dict[str, list[float]] = {name: [] for name in models}
    for fr in frames:
        o, d = fr["rays_o"], fr["rays_d"]
        for m in models.values():
            m.render_rays(o[:chunk], d[:chunk], chunk=chunk)
        best = {name: math.inf for name in models}
        for _ in range(repeats):
            for name, m in models.items():
                t0 = time.perf_counter()
                m.render_rays(o, d, chunk=chunk)
                best[name] = min(best[name], time.perf_counter() - t0)
        for name in models:
            seconds[name].append(best[name] * fr["total"] / o.shape[0])
    out = {}
    for name, ts in seconds.items():
        frame_s = float(np.mean(ts))
        out[name] = {"fps": 1.0 / frame_s, "frame_ms": 1000.0 * frame_s,
                     "rays_timed": int(frames[0]["rays_o"].shape[0]),
                     "rays_per_frame": int(frames[0]["total"]),
                     "extrapolated": bool(frames[0]["rays_o"].shape[0] < frames[0]["total"]),
                     "frames": len(frames), "repeats": int(repeats)}
    return out


def _point(method: str, size: str, depth, width, k, **extra) -> dict[str, Any]:
    row = {"method": method, "size": size, "depth": depth, "width": width, "K": k,
           "params": None, "mb": None, "flops_per_ray": None, "psnr": None, "ssim": None,
           "fps": None, "status": "ok"}
    row.update(extra)
    return row


def _measure_point(row: dict, onnx_path: Path, ctx: dict, chunk: int, max_rays: int,
                   fps_frames: int | None = None, repeats: int | None = None,
                   provider: str = "cpu") -> Any:
    """Open the model, score it and time it; fills row in place and returns the NerdfModel."""
    from nerdf.runtime.model import NerdfModel

    model = NerdfModel.open(onnx_path, provider=provider, threads=ctx["threads"])
    row["mb"] = onnx_path.stat().st_size / 1e6
    row["onnx"] = str(onnx_path.relative_to(ctx["out"]))
    q = evaluate_model(model, ctx["eval_cams"], ctx["eval_images"], chunk)
    row.update(psnr=q["psnr"], ssim=q["ssim"], psnr_per_view=[v["psnr"] for v in q["per_view"]])
    frames = frame_rays(ctx["fps_cams"][:fps_frames or len(ctx["fps_cams"])], max_rays)
    timing = measure_fps({"m": model}, frames, repeats or ctx["repeats"], chunk)["m"]
    row["fps"] = timing.pop("fps")
    row["timing"] = timing
    return model


# --------------------------------------------------------------------------- the sweep


def _distill_one(cfg, ctx: dict, settings: dict, path: Path, overrides: dict | None = None):
    """Distil one student with the run's shared budget; ``overrides`` set DistillConfig fields
    (the ablations' ovs / vdc_weight)."""
    from nerdf.train.distill import DistillConfig, HeldOut, distill

    steps = settings["steps"]
    warmup = 100 if steps is None else max(1, min(100, steps // 10))
    dcfg = DistillConfig(steps=steps, minutes=settings["minutes"], batch_rays=settings["batch"],
                         warmup_steps=warmup, eval_every=0, checkpoint_every=0,
                         bank_max_uses=settings["bank_max_uses"], seed=settings["seed"],
                         **(overrides or {}))
    last = [time.monotonic()]

    def progress(step, total, info):
        if time.monotonic() - last[0] > 30:
            last[0] = time.monotonic()
            _log(f"   step {step}/{total or '?'}: " + ", ".join(f"{k} {v}" for k, v in info.items()))

    held = HeldOut(ctx["eval_cams"], ctx["eval_images"], ctx.get("eval_depths"))
    metrics, student = distill(ctx["distill_teacher"], ctx["train_cams"], held, ctx["scene"], cfg,
                               dcfg, path, progress=progress, log=_log)
    return metrics, student.eval()


def bench_student(method: Method, cfg, ctx: dict, settings: dict, args, int8: bool
                  ) -> tuple[dict, Any]:
    """Distil, export, score and time one student (``cfg``, a StudentConfig of ``method``).
    Returns (row, student)."""
    from nerdf.export.onnx_export import ExportError, export_student
    from nerdf.train.distill import HeldOut

    row = _point(method.name, method.label(cfg), cfg.depth, cfg.width,
                 cfg.n_fourier if method.uses_k else None, head=method.head,
                 encoding=method.encoding(cfg), baseline=method.baseline,
                 grid=asdict(method.grid) if method.grid is not None else None)
    stem = method.stem(cfg)
    metrics, student = _distill_one(cfg, ctx, settings, ctx["models"] / f"{stem}.pt")
    row.update(params=int(student.n_params()), flops_per_ray=int(student.flops_per_ray()),
               train_steps=int(metrics["steps"]), train_seconds=float(metrics["wall_seconds"]),
               psnr_torch=metrics["held_out"].get("psnr"))
    onnx_path = ctx["models"] / f"{stem}.onnx"
    try:
        report = export_student(student, onnx_path, int8=int8, bench=False,
                                held_out_rays=HeldOut(ctx["eval_cams"], ctx["eval_images"]))
    except ExportError as err:
        row["status"] = f"export failed: {_one_line(err, 400)}"
        return row, student
    row["parity_max_abs"] = report["parity_max_abs"]
    if int8:
        row["int8_report"] = {k: report["int8"].get(k) for k in
                              ("path", "per_channel", "rgb_max_abs", "psnr_loss_db", "size_mb")}
    _measure_point(row, onnx_path, ctx, args.chunk, args.fps_rays)
    return row, student


def nerf_teacher(ctx: dict, settings: dict, args):
    """The NeRF teacher: --teacher when it is one, else trained briefly here. Returns
    (teacher module, info dict)."""
    from nerdf.train.teacher_training import train_teacher
    from nerdf.train.teachers import load_teacher

    given = ctx.get("given_teacher")
    if given is not None and type(given).__name__ == "NerfTeacher":
        return given, {"source": str(args.teacher), "trained_here": False}
    depth, width = settings["teacher_size"]
    path = ctx["models"] / "teacher_nerf.pt"
    steps, minutes = settings["teacher_steps"], settings["teacher_minutes"]
    _log(f"training the NeRF teacher {depth}x{width} (64 + 128 samples) for "
         f"{f'{steps} steps' if steps else f'{minutes} min'}")
    metrics = train_teacher(ctx["dataset"], model_type="nerf", out_path=path, steps=steps,
                            minutes=minutes, batch_rays=256 if settings["quick"] else None,
                            seed=settings["seed"], log=lambda m: _log("   " + m),
                            config={"depth": depth, "width": width},
                            eval_every=max(1, steps // 5) if steps else 200, eval_views=1,
                            eval_stride=8, final_eval_stride=1 if settings["quick"] else 4,
                            checkpoint_every_s=600.0)
    return load_teacher(path), {"source": "trained here", "trained_here": True,
                                "steps": metrics["steps"],
                                "train_seconds": metrics["train_seconds"],
                                "psnr_torch": metrics.get("psnr_test")}


def bench_nerf_teacher(teacher, info: dict, ctx: dict, args) -> list[dict]:
    """Rows for the NeRF teacher exported with 64 coarse samples and with 64 + 128."""
    from nerdf.export.onnx_export import ExportError, export_teacher

    rows = []
    cfg = teacher.config
    for coarse in (True, False):
        module = copy.deepcopy(teacher)
        module.config = {**cfg, "coarse_only": coarse}
        n = cfg["n_coarse"] if coarse else cfg["n_coarse"] + cfg["n_fine"]
        label = f"{cfg['n_coarse']}" if coarse else f"{cfg['n_coarse']}+{cfg['n_fine']}"
        net_params = sum(p.numel() for p in module.coarse.parameters())
        if not coarse and module.fine is not None:
            net_params += sum(p.numel() for p in module.fine.parameters())
        row = _point("NeRF teacher", label, cfg["depth"], cfg["width"], None,
                     params=int(net_params), flops_per_ray=int(module.flops_per_ray()),
                     samples=int(n), teacher=info)
        path = ctx["models"] / f"teacher_nerf_{label.replace('+', '_')}.onnx"
        _log(f"NeRF teacher {label} samples: export and measure")
        try:
            report = export_teacher(module, path, bench=False, n_parity_rays=1024)
            row["parity_max_abs"] = report["parity_max_abs"]
            _measure_point(row, path, ctx, args.teacher_chunk, args.teacher_fps_rays,
                           fps_frames=1, repeats=min(2, ctx["repeats"]))
        except ExportError as err:
            row["status"] = f"export failed: {_one_line(err, 400)}"
        rows.append(row)
        _log(f"   {_row_summary(row)}")
    return rows


def bench_grid_teacher(ctx: dict) -> dict:
    """Try to export the grid teacher (--teacher when it is one, else an untrained one of this
    scene: whether a graph exports does not depend on its weights)."""
    from nerdf.export.onnx_export import export_module
    from nerdf.train.grid_teacher import GridTeacher

    given = ctx.get("given_teacher")
    trained = given is not None and type(given).__name__ == "GridTeacher"
    grid = given if trained else GridTeacher({}, ctx["scene"])
    row = _point("grid teacher", f"{grid.config.get('n_samples', '?')} samples", None, None, None,
                 params=int(grid.n_params()), trained=trained)
    meta = {"head": "nerf", "scene": ctx["scene"], "model": {"type": "grid", **dict(grid.config)},
            "flops_per_ray": 0}
    path = ctx["models"] / "teacher_grid.onnx"
    try:
        with _quiet():  # the exporters print pages of diagnostics when a graph fails
            export_module(grid.eval(), meta, path, bench=False, n_parity_rays=1024)
    except Exception as err:  # any exporter failure (ExportError or other) means "does not export"
        row["status"] = f"does not export: {_one_line(err, 400)}"
        return row
    if not trained:
        row["status"] = ("exports (checked on an untrained grid of this scene); pass a trained "
                         "grid teacher with --teacher to measure it")
        path.unlink(missing_ok=True)
        return row
    _measure_point(row, path, ctx, ctx["teacher_chunk"], ctx["teacher_fps_rays"], fps_frames=1)
    return row


def _one_line(err: BaseException, limit: int = 300) -> str:
    """An exception as one plain line (whitespace collapsed, terminal colour codes dropped)."""
    return " ".join(_ANSI.sub("", str(err)).split())[:limit] or type(err).__name__


@contextlib.contextmanager
def _quiet():
    """Silence stdout and stderr, file descriptors included: torch's exporters print from C++
    (the TorchScript graph of a failed export) as well as through Python logging."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.CRITICAL)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)
        root.setLevel(level)


def _row_summary(row: dict) -> str:
    f = lambda v, spec: "-" if v is None else format(v, spec)
    return (f"{row['method']} {row['size']}: PSNR {f(row['psnr'], '.2f')} dB, "
            f"SSIM {f(row['ssim'], '.3f')}, {f(row['fps'], '.3g')} FPS"
            + ("" if row["status"] == "ok" else f" ({row['status'][:120]})"))


# --------------------------------------------------------------------------- analysis


def _ok(row: dict) -> bool:
    return row.get("status") == "ok" and all(
        isinstance(row.get(k), (int, float)) and math.isfinite(row[k]) for k in ("psnr", "fps"))


def right_sized(points: list[dict], tol_db: float = RIGHT_SIZE_TOL_DB) -> dict | None:
    """The cheapest NeRDF (FLOPs per ray; ties: higher PSNR) within tol_db of the best NeRDF."""
    cands = [p for p in points if p["method"] == "NeRDF" and _ok(p)]
    if not cands:
        return None
    best = max(p["psnr"] for p in cands)
    near = [p for p in cands if p["psnr"] >= best - tol_db]
    return min(near, key=lambda p: (p["flops_per_ray"], -p["psnr"]))


def closest(points: list[dict], depth: int, width: int, k: int | None = None) -> dict | None:
    """The measured point closest in (depth, log width, K) to the given size."""
    cands = [p for p in points if _ok(p)]
    if not cands:
        return None
    return min(cands, key=lambda p: (abs(math.log(p["width"] / width)) + abs(p["depth"] - depth) / 8
                                     + (abs((p["K"] or 0) - k) / 24 if k else 0.0)))


def nelf_at_fps(nelf: list[dict], fps: float) -> float | None:
    """NeLF PSNR interpolated at ``fps`` along its curve, linear in log FPS (None outside it)."""
    pts = sorted((math.log(p["fps"]), p["psnr"]) for p in nelf if _ok(p))
    if len(pts) < 2 or not pts[0][0] <= math.log(fps) <= pts[-1][0]:
        return None
    xs, ys = zip(*pts)
    return float(np.interp(math.log(fps), xs, ys))


def nerdf_minus_nelf(point: dict, nelf: list[dict]) -> tuple[float | None, str]:
    """PSNR(NeRDF point) - PSNR(NeLF) at the point's FPS, interpolated; else at equal size."""
    at = nelf_at_fps(nelf, point["fps"])
    if at is not None:
        return point["psnr"] - at, (f"NeLF curve interpolated (linear in log FPS) at "
                                    f"{point['fps']:.3g} FPS, the FPS of NeRDF {point['size']}")
    same = [p for p in nelf if _ok(p) and p["depth"] == point["depth"]
            and p["width"] == point["width"]]
    if same:
        return point["psnr"] - same[0]["psnr"], (
            f"equal size: the NeLF curve does not reach {point['fps']:.3g} FPS, so NeRDF "
            f"{point['size']} is compared with NeLF {same[0]['size']}")
    return None, f"no NeLF point at NeRDF {point['size']}'s FPS or size was measured"


def planes_vs_paper(points: list[dict]) -> list[dict]:
    """Each measured planes student against its baseline (same head, the paper's encoding) at the
    same depth, width and K: PSNR gain (dB, planes - paper) and FPS, params, MB and FLOPs ratios
    (planes / paper). Sizes without both points measured are left out."""
    out = []
    for p in points:
        if not p.get("baseline") or not _ok(p):
            continue
        twin = next((q for q in points if q["method"] == p["baseline"] and _ok(q)
                     and (q["depth"], q["width"], q["K"]) == (p["depth"], p["width"], p["K"])), None)
        if twin is None:
            continue
        ratio = lambda key: (p[key] / twin[key] if p.get(key) and twin.get(key) else None)
        out.append({"method": p["method"], "baseline": twin["method"], "size": p["size"],
                    "depth": p["depth"], "width": p["width"], "K": p["K"],
                    "psnr": p["psnr"], "psnr_baseline": twin["psnr"],
                    "psnr_gain_db": p["psnr"] - twin["psnr"],
                    "fps": p["fps"], "fps_baseline": twin["fps"], "fps_ratio": ratio("fps"),
                    "params_ratio": ratio("params"), "mb_ratio": ratio("mb"),
                    "flops_ratio": ratio("flops_per_ray")})
    return out


def compute_ratios(points: list[dict], stages: dict | None, precision: dict,
                   teacher_full: dict | None) -> tuple[dict, dict]:
    """The ratios of RATIO_KEYS (None where unmeasurable) and a note for each saying how or why
    not.

    Args:
        points: every measured row; stages: stage_breakdown of the reference NeRDF (or a dict
        with "status"); precision: {"int8": ..., "openvino": ...}; teacher_full: the NeRF
        teacher's 64+128 row.
    """
    r: dict[str, float | None] = {k: None for k in RATIO_KEYS}
    notes: dict[str, str] = {}
    if stages and stages.get("onnx_vs_torch_eager"):
        r["onnx_vs_torch_eager"] = stages["onnx_vs_torch_eager"]
        notes["onnx_vs_torch_eager"] = (
            f"torch eager time / onnxruntime time for the same {stages['rays']} rays of one frame "
            f"of {stages['model']}, chunk {stages['chunk']}, same threads, best of "
            f"{stages['repeats']} (>1: the graph is faster)")
    else:
        notes["onnx_vs_torch_eager"] = "no reference NeRDF was profiled" + _why(stages)
    if stages and stages.get("stages"):
        sh = stages["stages"]
        r["overhead_share"] = (sh["encoding"]["share"] or 0.0) + (sh["rendering"]["share"] or 0.0)
        notes["overhead_share"] = ("(encoding + rendering) / summed kernel time in onnxruntime's "
                                   f"profile of one frame of {stages['model']}")
    else:
        notes["overhead_share"] = "no profile" + _why(stages)
    if stages and stages.get("mlp_vs_gemm_ceiling"):
        r["mlp_vs_gemm_ceiling"] = stages["mlp_vs_gemm_ceiling"]
        c = stages["ceiling"]
        notes["mlp_vs_gemm_ceiling"] = (
            f"MLP achieved {stages['mlp_gflops']:.1f} GFLOP/s (profiled MLP kernel time, graph "
            f"FLOPs) / onnxruntime MatMul [{c['rows']}, {c['width']}] x [{c['width']}, "
            f"{c['width']}] {c['ort_matmul_gflops']:.1f} GFLOP/s (numpy: "
            f"{c['numpy_gflops']:.1f})")
    else:
        notes["mlp_vs_gemm_ceiling"] = "no profile" + _why(stages)
    nerdf = [p for p in points if p["method"] == "NeRDF"]
    if teacher_full is not None and _ok(teacher_full):
        twin = closest(nerdf, teacher_full["depth"], teacher_full["width"], PAPER_DEFAULT[2])
        if twin is not None:
            r["nerdf_vs_teacher_speedup"] = twin["fps"] / teacher_full["fps"]
            notes["nerdf_vs_teacher_speedup"] = (
                f"FPS of NeRDF {twin['size']} / FPS of the NeRF teacher D{teacher_full['depth']}-"
                f"W{teacher_full['width']} at {teacher_full['size']} samples, both onnxruntime "
                f"CPU, same frame and threads"
                + (" (teacher timed on a ray subset, extrapolated)"
                   if teacher_full.get("timing", {}).get("extrapolated") else ""))
        else:
            notes["nerdf_vs_teacher_speedup"] = "no NeRDF point was measured"
    else:
        notes["nerdf_vs_teacher_speedup"] = ("the NeRF teacher (64+128) was not measured"
                                             + (f": {teacher_full['status']}" if teacher_full else ""))
    int8 = precision.get("int8") or {}
    if int8.get("fps") and int8.get("fps_fp32"):
        r["int8_speedup"] = int8["fps"] / int8["fps_fp32"]
        r["int8_psnr_loss"] = int8["psnr_fp32"] - int8["psnr"]
        notes["int8_speedup"] = (f"FPS int8 / FPS fp32 of {int8['model']} (onnxruntime "
                                 "quantize_dynamic, MLP MatMuls int8), timed interleaved")
        notes["int8_psnr_loss"] = (f"held-out PSNR fp32 - int8 of {int8['model']}, both rendered "
                                   "through onnxruntime (positive: int8 is worse)")
    else:
        why = int8.get("status", "no int8 model was measured")
        notes["int8_speedup"] = notes["int8_psnr_loss"] = why
    target = right_sized(points)
    nelf = [p for p in points if p["method"] == "NeLF"]
    if target is not None:
        r["nerdf_minus_nelf_db_at_equal_fps"], how = nerdf_minus_nelf(target, nelf)
        notes["nerdf_minus_nelf_db_at_equal_fps"] = f"right-sized NeRDF {target['size']}: {how}"
    else:
        notes["nerdf_minus_nelf_db_at_equal_fps"] = "no NeRDF point was measured"
    pairs = [c for c in planes_vs_paper(points) if c["method"] == NERDF_PLANES_NAME]
    if pairs:
        d, w, k = PAPER_DEFAULT
        c = min(pairs, key=lambda c: (abs(math.log(c["width"] / w)) + abs(c["depth"] - d) / 8
                                      + abs((c["K"] or 0) - k) / 24))
        r["planes_minus_paper_db_at_equal_size"] = c["psnr_gain_db"]
        r["planes_vs_paper_fps_at_equal_size"] = c["fps_ratio"]
        where = (f"{NERDF_PLANES_NAME} {c['size']} against {c['baseline']} {c['size']} (the "
                 f"paper's encoding), the measured size closest to the paper's D{d} W{w} K{k}")
        notes["planes_minus_paper_db_at_equal_size"] = (
            f"held-out PSNR {c['psnr']:.2f} - {c['psnr_baseline']:.2f} dB: {where}; every size "
            "in planes_vs_paper")
        notes["planes_vs_paper_fps_at_equal_size"] = (
            f"FPS {c['fps']:.3g} / {c['fps_baseline']:.3g}: {where} (params x"
            f"{_fmt(c['params_ratio'], '.2f')}, FLOPs/ray x{_fmt(c['flops_ratio'], '.2f')})")
    else:
        notes["planes_minus_paper_db_at_equal_size"] = notes["planes_vs_paper_fps_at_equal_size"] = (
            f"no {NERDF_PLANES_NAME} point with a NeRDF point of the same size was measured "
            "(--no-planes, or an export failed)")
    for k, v in r.items():
        if v is not None and not math.isfinite(v):
            r[k] = None
            notes[k] += " (not finite)"
    return r, notes


def _why(section: dict | None) -> str:
    return f": {section['status']}" if section and section.get("status") else ""


# --------------------------------------------------------------------------- outputs


def _fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def _int(v) -> str:
    return "-" if v is None else f"{int(v):,}"


def write_markdown(path: Path, result: dict) -> None:
    s = result["settings"]
    w, h = s["size"]
    lines = [f"# nerdf-bench: {result['scene']}", "",
             f"Command: `{result['command']}`", "",
             f"FPS: onnxruntime {result['machine']['onnxruntime']} CPU, {w}x{h} frames, "
             f"{s['threads']} threads, best of {s['repeats']}, mean of {s['fps_frames']} held-out "
             f"camera(s) resized to {w}x{h} (model time on the frame's rays; ray generation "
             f"excluded). PSNR/SSIM: {result['eval']['views']} held-out view(s) at "
             f"{result['eval']['size']}, rendered through onnxruntime. Distillation budget per "
             f"model: {result['budget']}. Load average at start/end: "
             f"{result['machine']['load_start']} / {result['machine']['load_end']}.", "",
             "## Speed against accuracy", "",
             "| method | size | depth | width | K | params | MB | FLOPs/ray | PSNR | SSIM | FPS "
             "| encoding | note |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    right = result.get("right_sized") or {}
    for p in result["points"]:
        note = [] if p["status"] == "ok" else [p["status"]]
        if p["method"] == "NeRDF" and p["size"] == right.get("size"):
            note.insert(0, "**right-sized**")
        if p.get("timing", {}).get("extrapolated"):
            note.append(f"timed on {p['timing']['rays_timed']} rays, extrapolated")
        note_text = "; ".join(note).replace("|", "/")
        lines.append(
            f"| {p['method']} | {p['size']} | {_fmt(p['depth'], 'd')} | {_fmt(p['width'], 'd')} "
            f"| {_fmt(p['K'], 'd')} | {_int(p['params'])} | {_fmt(p['mb'], '.2f')} "
            f"| {_int(p['flops_per_ray'])} | {_fmt(p['psnr'], '.2f')} | {_fmt(p['ssim'], '.3f')} "
            f"| {_fmt(p['fps'], '.3g')} | {p.get('encoding') or '-'} | {note_text} |")
    lines += ["", "## Right-sized model", ""]
    if right:
        ref = result.get("reference_point") or {}
        lines.append(f"Cheapest NeRDF within {RIGHT_SIZE_TOL_DB} dB of the best NeRDF: "
                     f"**{right['size']}** ({_fmt(right['psnr'], '.2f')} dB, "
                     f"{_int(right['flops_per_ray'])} FLOPs/ray, {_fmt(right['fps'], '.3g')} FPS).")
        if ref and _ok(ref):
            lines.append(f"Against the reference {ref['size']}: "
                         f"{ref['flops_per_ray'] / right['flops_per_ray']:.2f}x fewer FLOPs, "
                         f"{_fmt(right['fps'] / ref['fps'], '.2f')}x the FPS, "
                         f"{_fmt(right['psnr'] - ref['psnr'], '+.2f')} dB.")
    else:
        lines.append("No NeRDF point was measured.")
    st = result.get("stages") or {}
    lines += ["", f"## Stage breakdown ({st.get('model', '-')}, onnxruntime profiler)", ""]
    if st.get("stages"):
        lines += ["| stage | ms per frame | share of kernel time |", "|---|---|---|"]
        for name in ("encoding", "mlp", "rendering", "other"):
            v = st["stages"][name]
            lines.append(f"| {name} | {_fmt(v['ms'], '.2f')} | {_fmt(v['share'], '.1%')} |")
        c = st["ceiling"]
        lines += ["", f"Rule: {st['rule']}.", "",
                  f"Kernels cover {_fmt(st['kernel_vs_wall'], '.1%')} of the profiled frame's wall "
                  f"time ({_fmt(st['wall_ms'], '.1f')} ms, {st['rays']} rays, chunk {st['chunk']}).",
                  f"FLOPs per ray: {_int(st.get('flops_per_ray'))} (MLP from the graph: "
                  f"{_int(st['mlp_flops_per_ray'])}). MLP achieved "
                  f"{_fmt(st['mlp_gflops'], '.1f')} GFLOP/s; fp32 GEMM ceiling "
                  f"[{c['rows']}, {c['width']}] x [{c['width']}, {c['width']}]: onnxruntime MatMul "
                  f"{_fmt(c['ort_matmul_gflops'], '.1f')} GFLOP/s, numpy "
                  f"{_fmt(c['numpy_gflops'], '.1f')} GFLOP/s (the ceiling used is onnxruntime's).",
                  f"Same rays: onnxruntime {_fmt(st.get('ort_seconds'), '.3f')} s, PyTorch eager "
                  f"{_fmt(st.get('torch_eager_seconds'), '.3f')} s."]
    else:
        lines.append(f"Not measured: {st.get('status', 'no reference model')}.")
    lines += ["", "## Precision and providers", ""]
    for name, v in result["precision"].items():
        if v.get("fps"):
            lines.append(f"- {name}: {_fmt(v['fps'], '.3g')} FPS against fp32 "
                         f"{_fmt(v.get('fps_fp32'), '.3g')} FPS; PSNR {_fmt(v['psnr'], '.2f')} dB "
                         f"against fp32 {_fmt(v.get('psnr_fp32'), '.2f')} dB ({v['model']}).")
        else:
            lines.append(f"- {name}: {v.get('status', 'not measured')}.")
    lines += ["", "## Ratios", "", "| ratio | value | how |", "|---|---|---|"]
    for k in RATIO_KEYS:
        lines.append(f"| {k} | {_fmt(result['ratios'][k], '.3g')} | "
                     f"{result['ratio_notes'][k].replace('|', '/')} |")
    lines += ["", "### Planes against the paper's encoding at equal size", ""]
    pairs = result.get("planes_vs_paper") or []
    if pairs:
        lines += ["| planes | paper | size | PSNR planes | PSNR paper | gain dB | FPS planes "
                  "| FPS paper | FPS ratio | params ratio | MB ratio | FLOPs ratio |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for c in pairs:
            lines.append(
                f"| {c['method']} | {c['baseline']} | {c['size']} | {_fmt(c['psnr'], '.2f')} "
                f"| {_fmt(c['psnr_baseline'], '.2f')} | {_fmt(c['psnr_gain_db'], '+.2f')} "
                f"| {_fmt(c['fps'], '.3g')} | {_fmt(c['fps_baseline'], '.3g')} "
                f"| {_fmt(c['fps_ratio'], '.2f')} | {_fmt(c['params_ratio'], '.2f')} "
                f"| {_fmt(c['mb_ratio'], '.2f')} | {_fmt(c['flops_ratio'], '.2f')} |")
    else:
        lines.append("Not measured (--no-planes, or no planes student was exported beside its "
                     "baseline).")
    lines.append("")
    path.write_text("\n".join(lines))


def _pareto(pts: list[dict]) -> list[dict]:
    """Points no other point beats in both FPS and PSNR, by increasing FPS."""
    front = [p for p in pts if not any(q["fps"] >= p["fps"] and q["psnr"] > p["psnr"]
                                       or q["fps"] > p["fps"] and q["psnr"] >= p["psnr"]
                                       for q in pts)]
    return sorted(front, key=lambda p: p["fps"])


PLOT_STYLES: dict[str, tuple[str, str]] = {   # method -> (colour, marker), one each
    "NeRDF": ("tab:blue", "o"), "NeLF": ("tab:orange", "s"),
    NERDF_PLANES_NAME: ("tab:cyan", "h"), NELF_PLANES_NAME: ("tab:pink", "X"),
    "NeRF teacher": ("tab:green", "^"), "grid teacher": ("tab:olive", "v"),
    "NeRDF int8": ("tab:purple", "D"), "NeRDF OpenVINO": ("tab:brown", "P")}
_SPARE_STYLES = (("tab:gray", "x"), ("black", "+"), ("tab:gray", "1"), ("black", "*"))

# Where a point's label may go, tried in order: (dx, dy) in points from the point, horizontal and
# vertical alignment of the text; the last ones are farther out, with a leader line.
_LABEL_SLOTS = [(dx, dy, ha, va) for dx, dy, ha, va in (
    (5, 3, "left", "bottom"), (5, -3, "left", "top"), (-5, 3, "right", "bottom"),
    (-5, -3, "right", "top"), (0, 7, "center", "bottom"), (0, -7, "center", "top"),
    (9, 0, "left", "center"), (-9, 0, "right", "center"))] + [
    (dx, dy, ha, va) for r in (16, 26) for dx, dy, ha, va in (
        (r, r, "left", "bottom"), (r, -r, "left", "top"), (-r, r, "right", "bottom"),
        (-r, -r, "right", "top"), (0, r + 4, "center", "bottom"), (0, -r - 4, "center", "top"))]


def plot_styles(methods: list[str]) -> dict[str, tuple[str, str]]:
    """(colour, marker) of each method: PLOT_STYLES, then spare ones no other method uses."""
    spare = [st for st in _SPARE_STYLES if st not in PLOT_STYLES.values()]
    out = {}
    for m in methods:
        out[m] = PLOT_STYLES[m] if m in PLOT_STYLES else (spare.pop(0) if spare else
                                                          ("tab:gray", f"${len(out)}$"))
    return out


def _place_labels(fig, ax, items: list[tuple[str, float, float, str]],
                  markers: list[tuple[float, ...]] | None = None, marker_pt: float = 4.0
                  ) -> list[tuple[str, tuple[float, float, float, float]]]:
    """Annotate (text, x, y, colour) items so that no two labels overlap, no label covers a
    marker and every label stays inside the axes: each takes the first free slot of _LABEL_SLOTS
    (the far ones with a leader line); one with no free slot is left out (the table names every
    point). ``markers``: (x, y) or (x, y, radius in points) of every marker (default: the items',
    radius ``marker_pt``). Call after the axes' limits are final. Returns (text, display bbox x0, y0, x1, y1)
    of each label placed."""
    from matplotlib.text import Text
    from matplotlib.transforms import Bbox

    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    inside = ax.get_window_extent(renderer)
    taken = []
    for m in (markers if markers is not None else [i[1:3] for i in items]):
        px, py = ax.transData.transform(m[:2])
        r = (m[2] if len(m) > 2 else marker_pt) * fig.dpi / 72.0
        taken.append(Bbox.from_extents(px - r, py - r, px + r, py + r))
    placed = []
    for text, x, y, colour in items:
        for dx, dy, ha, va in _LABEL_SLOTS:
            far = max(abs(dx), abs(dy)) > 10
            ann = ax.annotate(text, (x, y), xytext=(dx, dy), textcoords="offset points", ha=ha,
                              va=va, fontsize=7, color=colour, zorder=5,
                              arrowprops={"arrowstyle": "-", "color": colour, "lw": 0.6,
                                          "alpha": 0.7} if far else None)
            ann.get_window_extent(renderer)           # positions the text
            box = Text.get_window_extent(ann, renderer).padded(1.0)
            free = (inside.x0 <= box.x0 and box.x1 <= inside.x1 and inside.y0 <= box.y0
                    and box.y1 <= inside.y1 and not any(box.overlaps(b) for b in taken))
            if free:
                taken.append(box)
                placed.append((text, (box.x0, box.y0, box.x1, box.y1)))
                break
            ann.remove()
    return placed


def write_plot(path: Path, result: dict) -> list[tuple[str, tuple[float, float, float, float]]]:
    """PSNR against log FPS, one curve (Pareto front line + all points) per method, each method
    its own colour and marker, the legend outside the axes and the curve points labelled with
    their size without overlaps (_place_labels). Returns the labels placed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5.5), dpi=120)
    points = [p for p in result["points"] if _ok(p)]
    sweeps = {m["name"] for m in result.get("methods") or []} or {m.name for m in PAPER_METHODS}
    methods = list(dict.fromkeys(p["method"] for p in points))
    styles = plot_styles(methods)
    labels: list[tuple[str, float, float, str]] = []
    for method in methods:
        pts = [p for p in points if p["method"] == method]
        colour, marker = styles[method]
        ax.scatter([p["fps"] for p in pts], [p["psnr"] for p in pts], color=colour, marker=marker,
                   alpha=0.8, zorder=3)
        # A sweep's curve is its Pareto front (every size is still a dot); a method measured at
        # a few settings (the teacher's 64 and 64+128 samples) is one line through them all.
        sweep = method in sweeps and len(pts) > 2
        line = _pareto(pts) if sweep else sorted(pts, key=lambda p: p["fps"])
        ax.plot([p["fps"] for p in line], [p["psnr"] for p in line], color=colour,
                marker=marker, label=f"{method} (line: Pareto front)" if sweep else method,
                zorder=2)
        labels += [(p["size"], p["fps"], p["psnr"], colour) for p in line]  # the curve only
    right = result.get("right_sized")
    if right and _ok(right):
        ax.scatter([right["fps"]], [right["psnr"]], s=320, marker="*", facecolors="none",
                   edgecolors="red", linewidths=1.8, zorder=4,
                   label=f"right-sized NeRDF {right['size']}")
    if not points:
        ax.text(0.5, 0.5, "no point was measured", transform=ax.transAxes, ha="center")
    ax.set_xscale("log")
    if points:  # room for the labels at the edges
        ax.margins(x=0.12, y=0.1)
    s = result["settings"]
    ax.set_xlabel(f"FPS (onnxruntime CPU, {s['size'][0]}x{s['size'][1]}, {s['threads']} threads; "
                  "log scale)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title(f"nerdf-bench: {result['scene']}")
    ax.grid(True, which="both", alpha=0.3)
    if points:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    markers = [(p["fps"], p["psnr"]) for p in points]
    if right and _ok(right):
        markers.append((right["fps"], right["psnr"], 10.0))  # the star, s=320: about 10 pt
    placed = _place_labels(fig, ax, labels, markers)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return placed


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- the run


def _load(args, settings: dict) -> dict:
    """Dataset, cameras and teachers into a context dict."""
    from nerdf.train import builtin
    from nerdf.train.cli_train import _with_pose_distribution
    from nerdf.train.datasets import load_dataset
    from nerdf.train.teachers import load_teacher

    if args.scene:
        w, h = settings["scene_size"]
        dataset, analytic = builtin.load_builtin(args.scene, args.cache, settings["scene_views"],
                                                 w, h, settings["seed"], log=_log)
        source = args.scene
    else:
        if not Path(args.data).is_dir():
            raise BenchError(f"{args.data}: dataset folder not found")
        dataset, analytic = load_dataset(args.data, factor=args.factor), None
        source = str(args.data)
    dataset = _with_pose_distribution(dataset)
    train_cams, _ = dataset.subset("train")
    test_cams, test_images = dataset.subset("test")
    if not test_cams:
        raise BenchError(f"{source}: the dataset has no test views to score on")
    n_eval = min(len(test_cams), args.eval_views or len(test_cams))
    w, h = settings["size"]
    given = load_teacher(args.teacher) if args.teacher else None
    return {"dataset": dataset, "scene": dataset.scene, "source": source,
            "train_cams": train_cams, "eval_cams": test_cams[:n_eval],
            "eval_images": test_images[:n_eval],
            "eval_depths": (dataset.depths[dataset.split["test"]][:n_eval]
                            if dataset.depths is not None else None),
            "fps_cams": [c.resized(w, h) for c in test_cams[:settings["fps_frames"]]],
            "analytic": analytic, "given_teacher": given}


def _reference_config(settings: dict):
    d, w, k = PAPER_DEFAULT
    depth = min(settings["depths"], key=lambda v: abs(v - d))
    width = min(settings["widths"], key=lambda v: abs(math.log(v / w)))
    return depth, width, min(settings["ks"], key=lambda v: abs(v - k))


def _precision_and_providers(ref_row: dict, ctx: dict, args) -> dict:
    """int8 copy and OpenVINO EP of the reference NeRDF, timed interleaved with its fp32 CPU run."""
    import onnxruntime as ort

    from nerdf.runtime.model import NerdfModel

    out: dict[str, dict] = {"int8": {}, "openvino": {}}
    fp32_path = ctx["out"] / ref_row["onnx"]
    int8_path = fp32_path.with_name(fp32_path.name[:-5] + ".int8.onnx")
    models = {"fp32": NerdfModel.open(fp32_path, "cpu", ctx["threads"])}
    quality = {"fp32": {"psnr": ref_row["psnr"], "ssim": ref_row["ssim"]}}
    if int8_path.is_file():
        models["int8"] = NerdfModel.open(int8_path, "cpu", ctx["threads"])
        quality["int8"] = evaluate_model(models["int8"], ctx["eval_cams"], ctx["eval_images"],
                                         args.chunk)
    else:
        out["int8"] = {"status": f"no int8 copy was written ({ref_row.get('status')})"}
    if "OpenVINOExecutionProvider" in ort.get_available_providers():
        try:
            models["openvino"] = NerdfModel.open(fp32_path, "openvino", ctx["threads"])
            quality["openvino"] = evaluate_model(models["openvino"], ctx["eval_cams"],
                                                 ctx["eval_images"], args.chunk)
        except Exception as err:  # a provider that fails to start is a result, not a crash
            out["openvino"] = {"status": f"OpenVINO EP failed: {_one_line(err)}"}
    else:
        out["openvino"] = {"status": "not installed (onnxruntime has no OpenVINOExecutionProvider;"
                                     " the onnxruntime-openvino wheel provides it)"}
    timing = measure_fps(models, frame_rays(ctx["fps_cams"], args.fps_rays), ctx["repeats"],
                         args.chunk)
    for name in models:
        if name == "fp32":
            continue
        out[name] = {"model": ref_row["size"], "fps": timing[name]["fps"],
                     "fps_fp32": timing["fp32"]["fps"], "psnr": quality[name]["psnr"],
                     "ssim": quality[name]["ssim"], "psnr_fp32": quality["fp32"]["psnr"],
                     "file": str((int8_path if name == "int8" else fp32_path).relative_to(ctx["out"])),
                     "mb": (int8_path if name == "int8" else fp32_path).stat().st_size / 1e6,
                     "provider": models[name].providers[0]}
    return out


def run(args) -> int:
    import onnxruntime as ort
    import torch

    from nerdf.export import profiling

    if args.suite == "stability":
        from nerdf.export.stability import run_stability
        return run_stability(args, _log)
    t_start = time.monotonic()
    settings = settings_from_args(args)
    settings["seed"] = args.seed
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = args.threads or torch.get_num_threads()
    settings["threads"] = threads
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    models_dir = out / "models"
    models_dir.mkdir(exist_ok=True)
    load_start = [round(v, 2) for v in os.getloadavg()]

    ctx = _load(args, settings)
    ctx.update(out=out, models=models_dir, threads=threads, repeats=settings["repeats"],
               teacher_chunk=args.teacher_chunk, teacher_fps_rays=args.teacher_fps_rays)
    _log(f"{ctx['source']}: {len(ctx['train_cams'])} train / {len(ctx['eval_cams'])} held-out "
         f"views; FPS at {settings['size'][0]}x{settings['size'][1]}, {threads} threads")

    if args.ablations:
        return run_ablation_study(args, settings, ctx, t_start)
    teacher, teacher_info = nerf_teacher(ctx, settings, args)
    if ctx["analytic"] is not None:
        ctx["distill_teacher"] = ctx["analytic"]
        distill_from = f"the analytic field of {ctx['source']}"
    elif ctx["given_teacher"] is not None:
        ctx["distill_teacher"] = ctx["given_teacher"]
        distill_from = f"--teacher {args.teacher}"
    else:
        ctx["distill_teacher"] = teacher
        distill_from = "the NeRF teacher trained in this run"

    ref_dwk = _reference_config(settings)
    configs = sweep_configs(settings)
    points: list[dict] = []
    reference_student, reference_row = None, None
    for i, (method, cfg) in enumerate(configs, 1):
        is_ref = method is NERDF and (cfg.depth, cfg.width, cfg.n_fourier) == ref_dwk
        _log(f"[{i}/{len(configs)}] {method.name} {method.label(cfg)}: distil from "
             f"{distill_from}, export{' (+ int8)' if is_ref else ''}, measure")
        row, student = bench_student(method, cfg, ctx, settings, args, int8=is_ref)
        row["reference"] = is_ref
        points.append(row)
        _log(f"   {_row_summary(row)}")
        if is_ref:
            reference_student, reference_row = student, row

    teacher_rows = bench_nerf_teacher(teacher, teacher_info, ctx, args)
    points += teacher_rows
    _log("grid teacher: trying the export")
    grid_row = bench_grid_teacher(ctx)
    points.append(grid_row)
    _log(f"   {_row_summary(grid_row)}")

    stages: dict[str, Any] = {"status": "the reference NeRDF was not exported"}
    precision: dict[str, dict] = {"int8": {"status": "the reference NeRDF was not exported"},
                                  "openvino": {"status": "the reference NeRDF was not exported"}}
    if reference_row is not None and reference_row["status"] == "ok":
        _log(f"profiling the reference NeRDF {reference_row['size']} (stages, GEMM ceiling, "
             "PyTorch eager)")
        fr = frame_rays(ctx["fps_cams"][:1])[0]
        try:
            stages = profiling.stage_breakdown(out / reference_row["onnx"], reference_student,
                                               fr["rays_o"], fr["rays_d"], threads, args.chunk,
                                               settings["repeats"], settings["gemm_rows"])
            stages["model"] = f"NeRDF {reference_row['size']}"
        except ValueError as err:
            stages = {"status": f"profiling failed: {_one_line(err)}"}
        _log("int8 and providers of the reference NeRDF")
        precision = _precision_and_providers(reference_row, ctx, args)
        for name, v in precision.items():
            if v.get("fps"):
                row = _point(f"NeRDF {'int8' if name == 'int8' else 'OpenVINO'}",
                             reference_row["size"], reference_row["depth"],
                             reference_row["width"], reference_row["K"],
                             params=reference_row["params"], mb=v["mb"],
                             flops_per_ray=reference_row["flops_per_ray"], psnr=v["psnr"],
                             ssim=v["ssim"], fps=v["fps"], provider=v["provider"], onnx=v["file"],
                             encoding=reference_row.get("encoding"))
                points.append(row)

    right = right_sized(points)
    ratios, notes = compute_ratios(points, stages, precision, teacher_rows[-1])
    result = {
        **_run_header(args, settings, ctx, distill_from),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor(), "onnxruntime": ort.__version__,
                    "torch": torch.__version__, "numpy": np.__version__,
                    "load_start": load_start, "load_end": [round(v, 2) for v in os.getloadavg()]},
        "methods": [asdict(m) for m in sweep_methods(settings)],
        "points": points,
        "right_sized": right,
        "right_size_rule": f"cheapest NeRDF by FLOPs per ray within {RIGHT_SIZE_TOL_DB} dB of "
                           "the best NeRDF PSNR",
        "reference_point": reference_row,
        "stages": stages, "precision": precision, "teacher": teacher_info,
        "ratios": ratios, "ratio_notes": notes,
        "planes_vs_paper": planes_vs_paper(points),
        "seconds": round(time.monotonic() - t_start, 1),
    }
    _atomic_write(out / "bench.json", json.dumps(result, indent=2, default=_json_default))
    write_markdown(out / "bench.md", result)
    write_plot(out / "psnr_vs_fps.png", result)
    _log(f"wrote {out / 'bench.json'}, bench.md, psnr_vs_fps.png in {result['seconds']:.0f} s")
    if right:
        print(f"right-sized NeRDF: {right['size']} ({right['psnr']:.2f} dB, "
              f"{right['fps']:.3g} FPS, {right['flops_per_ray']:,} FLOPs/ray)")
    for k in RATIO_KEYS:
        print(f"{k}: {_fmt(ratios[k], '.3g')}  ({notes[k]})")
    return 0


def _run_header(args, settings: dict, ctx: dict, distill_from: str) -> dict[str, Any]:
    """The keys every bench.json starts with: command, scene, teacher, settings, budget, eval."""
    return {
        "version": 1,
        "command": " ".join([PROG, *(sys.argv[1:] if args.argv is None else args.argv)]),
        "scene": ctx["source"], "distilled_from": distill_from,
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()},
        "budget": (f"{settings['steps']} steps" if settings["steps"] else
                   f"{settings['minutes']} min") + f", batch {settings['batch']} rays",
        "eval": {"views": len(ctx["eval_cams"]),
                 "size": f"{ctx['eval_cams'][0].width}x{ctx['eval_cams'][0].height}"},
    }


def run_ablation_study(args, settings: dict, ctx: dict, t_start: float) -> int:
    """--ablations: distil every variant of export/ablations.py and write its tables."""
    from nerdf.export import ablations
    from nerdf.train.student import StudentConfig

    if ctx["analytic"] is not None:
        ctx["distill_teacher"], distill_from = ctx["analytic"], f"the analytic field of {ctx['source']}"
    elif ctx["given_teacher"] is not None:
        ctx["distill_teacher"], distill_from = ctx["given_teacher"], f"--teacher {args.teacher}"
    else:
        raise BenchError("--ablations on a dataset needs --teacher (a trained teacher checkpoint)")
    depth, width = settings["ablation_size"]
    base = StudentConfig(head="fourier", depth=depth, width=width,
                         n_fourier=min(settings["ks"], key=lambda k: abs(k - PAPER_DEFAULT[2])))

    def distil(cfg, overrides, path):
        metrics, _ = _distill_one(cfg, ctx, settings, path, overrides)
        _log(f"   {metrics['held_out'].get('psnr', float('nan')):.2f} dB in "
             f"{metrics['wall_seconds']:.0f} s")
        return metrics

    study = ablations.run_ablations(base, distil, ctx["models"], _log)
    result = {**_run_header(args, settings, ctx, distill_from),
              "ablations": study, "seconds": round(time.monotonic() - t_start, 1)}
    out = ctx["out"]
    _atomic_write(out / "bench.json", json.dumps(result, indent=2, default=_json_default))
    lines = [f"# nerdf-bench --ablations: {ctx['source']}", "",
             f"`{result['command']}`", "", f"Distilled from {distill_from}; {result['budget']}; "
             f"{result['eval']['views']} held-out views at {result['eval']['size']}.", ""]
    _atomic_write(out / "bench.md", "\n".join(lines + ablations.markdown(study)) + "\n")
    _log(f"wrote {out / 'bench.json'} and bench.md in {result['seconds']:.0f} s")
    for r in study["rows"]:
        print(f"table {r['table']}: {r['name']}: {_fmt(r['psnr'], '.2f')} dB")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = argv
    return run_command(PROG, lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
