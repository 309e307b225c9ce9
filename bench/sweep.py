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

import contextlib
import copy
import dataclasses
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

from nerdf.bench.analysis import compute_ratios, frontier, planes_vs_paper, right_sized
from nerdf.bench.methods import (
    NERDF,
    PAPER_DEFAULT,
    PROG,
    RATIO_KEYS,
    RIGHT_SIZE_TOL_DB,
    BenchError,
    Method,
    SweepSettings,
    VmSpec,
    sweep_configs,
    sweep_methods,
)
from nerdf.bench.report import fmt, json_default, write_markdown, write_plot
from nerdf.runtime import cpu
from nerdf.runtime.files import write_text_atomic
from nerdf.runtime.timing import interleaved_best_of

_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass
class SweepContext:
    """What a sweep measures against: the data (bench.sweep._load) and where it runs."""

    dataset: Any
    scene: Any                     # SceneInfo
    source: str                    # the dataset folder or builtin spec
    train_cams: list
    eval_cams: list                # held-out cameras scored (at the dataset's resolution)
    eval_images: np.ndarray
    eval_depths: np.ndarray | None
    fps_cams: list                 # held-out cameras resized to the FPS frame
    analytic: Any                  # a built-in scene's exact teacher, else None
    given_teacher: Any             # --teacher, else None
    out: Path | None = None
    models: Path | None = None     # OUTDIR/models: checkpoints and ONNX files
    threads: int | None = None
    repeats: int = 3
    teacher_chunk: int = 0
    teacher_fps_rays: int = 0
    distill_teacher: Any = None    # what the students are distilled from


@dataclass(frozen=True)
class SweepOptions:
    """What the command asks of a sweep besides its budgets (SweepSettings): what it measures,
    where it writes, how it renders and times. bench.cli.sweep_options builds it from the
    command's options; nothing here is recorded in bench.json's settings."""

    output: Path                   # OUTDIR
    command: str                   # the command line, as bench.json records it
    data: str | None = None        # a dataset folder, or
    scene: str | None = None       # a built-in scene (builtin:forward | builtin:orbit)
    factor: int | None = None      # the dataset's image downscale factor
    cache: Path = Path("runs") / "scenes"   # where built-in scenes are generated
    eval_views: int | None = None  # held-out views scored (None: all)
    teacher: str | None = None     # --teacher: a teacher checkpoint
    ablations: bool = False        # the paper's ablations instead of the sweep
    threads: int | None = None     # torch and onnxruntime threads (None: torch's default)
    chunk: int = 8192              # rays per onnxruntime call (students)
    teacher_chunk: int = 1024      # rays per onnxruntime call (teachers)
    fps_rays: int = 0              # students are timed on at most this many rays a frame (0: all)
    teacher_fps_rays: int = 8192   # teachers likewise


_START = time.monotonic()


def log(msg: str) -> None:
    print(f"[{PROG} {time.monotonic() - _START:6.0f}s] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- measuring


def evaluate_model(model, cameras: list, images: np.ndarray, chunk: int) -> dict[str, Any]:
    """PSNR / SSIM of a NerdfModel's renders of held-out cameras (onnxruntime) against images."""
    from nerdf.runtime.metrics import psnr
    from nerdf.train.evaluation import ssim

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
        camera = cam
        total = o.shape[0]
        if max_rays and total > max_rays:
            idx = np.linspace(0, total - 1, int(max_rays)).astype(np.int64)
            o, d = o[idx], d[idx]
        frames.append({"rays_o": np.ascontiguousarray(o, np.float32),
                       "rays_d": np.ascontiguousarray(d, np.float32), "total": int(total),
                       "camera": camera})
    return frames


def measure_fps(models: dict[str, Any], frames: list[dict], repeats: int, chunk: int
                ) -> dict[str, dict[str, Any]]:
    """Frames per second of each NerdfModel on the same frames, interleaved so the models share the
    machine's load: per frame one warm-up chunk, then best of ``repeats``; frame time scaled from
    the rays timed to the frame's rays; FPS = 1 / mean frame time. Frame models (upsample > 1)
    render the whole frame of the camera each time (their cost is not per ray)."""
    seconds: dict[str, list[float]] = {name: [] for name in models}
    for fr in frames:
        o, d = fr["rays_o"], fr["rays_d"]

        def once(m, warm=False):
            if getattr(m, "upsample", 1) > 1:
                m.render_camera(fr["camera"], chunk=chunk)
                return 1.0
            m.render_rays(o[:chunk] if warm else o, d[:chunk] if warm else d, chunk=chunk)
            return fr["total"] / o.shape[0]

        for m in models.values():
            once(m, warm=True)
        scale = {}

        def timed(name, m):
            def call():
                scale[name] = once(m)
            return call

        best = interleaved_best_of({name: timed(name, m) for name, m in models.items()},
                                   repeats, warmup=0)
        for name in models:
            seconds[name].append(best[name] * scale[name])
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


def _measure_point(row: dict, onnx_path: Path, ctx: SweepContext, chunk: int, max_rays: int,
                   fps_frames: int | None = None, repeats: int | None = None,
                   provider: str = "cpu") -> Any:
    """Open the model, score it and time it; fills row in place and returns the NerdfModel."""
    from nerdf.runtime.model import NerdfModel

    model = NerdfModel.open(onnx_path, provider=provider, threads=ctx.threads)
    row["mb"] = onnx_path.stat().st_size / 1e6
    row["onnx"] = str(onnx_path.relative_to(ctx.out))
    q = evaluate_model(model, ctx.eval_cams, ctx.eval_images, chunk)
    row.update(psnr=q["psnr"], ssim=q["ssim"], psnr_per_view=[v["psnr"] for v in q["per_view"]])
    frames = frame_rays(ctx.fps_cams[:fps_frames or len(ctx.fps_cams)], max_rays)
    timing = measure_fps({"m": model}, frames, repeats or ctx.repeats, chunk)["m"]
    row["fps"] = timing.pop("fps")
    row["timing"] = timing
    return model


# --------------------------------------------------------------------------- the sweep


def _distill_one(cfg, ctx: SweepContext, settings: SweepSettings, path: Path, overrides: dict | None = None):
    """Distil one student with the run's shared budget; ``overrides`` set DistillConfig fields
    (the ablations' ovs / vdc_weight)."""
    from nerdf.train.distill import DistillConfig, HeldOut, distill

    steps = settings.steps
    warmup = 100 if steps is None else max(1, min(100, steps // 10))
    dcfg = DistillConfig(steps=steps, minutes=settings.minutes, batch_rays=settings.batch,
                         warmup_steps=warmup, eval_every=0, checkpoint_every=0,
                         bank_max_uses=settings.bank_max_uses, seed=settings.seed,
                         **(overrides or {}))
    last = [time.monotonic()]

    def progress(step, total, info):
        if time.monotonic() - last[0] > 30:
            last[0] = time.monotonic()
            log(f"   step {step}/{total or '?'}: " + ", ".join(f"{k} {v}" for k, v in info.items()))

    held = HeldOut(ctx.eval_cams, ctx.eval_images, ctx.eval_depths)
    metrics, student = distill(ctx.distill_teacher, ctx.train_cams, held, ctx.scene, cfg,
                               dcfg, path, progress=progress, log=log)
    return metrics, student.eval()


def bench_student(method: Method, cfg, ctx: SweepContext, settings: SweepSettings,
                  options: SweepOptions, int8: bool
                  ) -> tuple[dict, Any]:
    """Distil, export, score and time one student (``cfg``, a StudentConfig of ``method``).
    Returns (row, student)."""
    from nerdf.export.errors import ExportError
    from nerdf.export.onnx_export import export_student
    from nerdf.train.distill import HeldOut

    row = _point(method.name, method.label(cfg), cfg.depth, cfg.width,
                 cfg.n_fourier if method.uses_k else None, head=method.head,
                 encoding=method.encoding(cfg), baseline=method.baseline,
                 grid=asdict(method.grid) if method.grid is not None else None)
    stem = method.stem(cfg)
    metrics, student = _distill_one(cfg, ctx, settings, ctx.models / f"{stem}.pt")
    row.update(params=int(student.n_params()), flops_per_ray=int(student.flops_per_ray()),
               train_steps=int(metrics["steps"]), train_seconds=float(metrics["wall_seconds"]),
               psnr_torch=metrics["held_out"].get("psnr"))
    onnx_path = ctx.models / f"{stem}.onnx"
    try:
        report = export_student(student, onnx_path, int8=int8, bench=False,
                                held_out_rays=HeldOut(ctx.eval_cams, ctx.eval_images))
    except ExportError as err:
        row["status"] = f"export failed: {_one_line(err, 400)}"
        return row, student
    row["parity_max_abs"] = report["parity_max_abs"]
    if int8:
        row["int8_report"] = {k: report["int8"].get(k) for k in
                              ("path", "per_channel", "rgb_max_abs", "psnr_loss_db", "size_mb")}
    _measure_point(row, onnx_path, ctx, options.chunk, options.fps_rays)
    return row, student


def bench_frame_models(student, base_row: dict, ctx: SweepContext, settings: SweepSettings,
                       options: SweepOptions) -> list[dict]:
    """Frame models of one trained student (nerdf-train upsampler's training, one network
    evaluation per f x f pixels), each exported fp32 and int8, scored and timed like the rest."""
    import copy

    from nerdf.export.errors import ExportError
    from nerdf.export.onnx_export import export_student
    from nerdf.train.distill import HeldOut
    from nerdf.train.upsampler import UpsamplerConfig, train_upsampler

    rows = []
    rig = "forward" if ctx.scene.kind == "ndc" else "orbit"
    for f in settings.upsample:
        frame_student = copy.deepcopy(student)
        cfg = UpsamplerConfig(factor=f, frames=settings.upsampler_frames,
                              steps=settings.upsampler_steps, seed=settings.seed)
        metrics = train_upsampler(frame_student, ctx.train_cams, rig, cfg)
        stem = f"{Path(base_row['onnx']).stem}_up{f}"
        onnx_path = ctx.models / f"{stem}.onnx"
        try:
            export_student(frame_student, onnx_path, int8=True, bench=False,
                           held_out_rays=HeldOut(ctx.eval_cams, ctx.eval_images))
        except ExportError as err:
            rows.append(_point(f"NeRDF x{f}", f"{base_row['size']} x{f}", base_row["depth"],
                               base_row["width"], base_row["K"],
                               status=f"export failed: {_one_line(err, 400)}"))
            continue
        for suffix, name in ((".onnx", f"NeRDF x{f}"), (".int8.onnx", f"NeRDF x{f} int8")):
            row = _point(name, f"{base_row['size']} x{f}", base_row["depth"], base_row["width"],
                         base_row["K"], params=int(frame_student.n_params()),
                         flops_per_ray=int(round(frame_student.flops_per_pixel())),
                         upsample=f, upsampler=metrics, encoding=base_row.get("encoding"),
                         precision="int8" if "int8" in suffix else "fp32")
            _measure_point(row, ctx.models / f"{stem}{suffix}", ctx, options.chunk,
                           options.fps_rays)
            rows.append(row)
            log(f"   {_row_summary(row)}")
    return rows


def retime_interleaved(points: list[dict], ctx: SweepContext, options: SweepOptions) -> int:
    """Time every student point's ONNX file again in one interleaved measurement (each round
    times every model once: all share the machine's load), replacing each row's fps. Teachers
    keep their own timing (a NeRF teacher frame takes minutes). Returns how many were timed."""
    from nerdf.runtime.model import NerdfModel

    models = {}
    for i, row in enumerate(points):
        if row.get("status") == "ok" and row.get("onnx") and "teacher" not in row["method"] \
                and "OpenVINO" not in row["method"]:
            models[i] = NerdfModel.open(ctx.out / row["onnx"], provider="cpu", threads=ctx.threads)
    if not models:
        return 0
    timing = measure_fps(models, frame_rays(ctx.fps_cams, options.fps_rays), ctx.repeats,
                         options.chunk)
    for i, t in timing.items():
        points[i]["fps_separate"] = points[i]["fps"]
        points[i]["fps"] = t.pop("fps")
        points[i]["timing"] = {**t, "interleaved_with": len(models)}
    return len(models)


def nerf_teacher(ctx: SweepContext, settings: SweepSettings, options: SweepOptions):
    """The NeRF teacher: --teacher when it is one, else trained briefly here. Returns
    (teacher module, info dict)."""
    from nerdf.train.teacher_training import train_teacher
    from nerdf.train.teachers import load_teacher

    given = ctx.given_teacher
    if given is not None and type(given).__name__ == "NerfTeacher":
        return given, {"source": str(options.teacher), "trained_here": False}
    if not settings.nerf_teacher:
        return None, {"source": "none (--no-nerf-teacher)", "trained_here": False}
    depth, width = settings.teacher_size
    path = ctx.models / "teacher_nerf.pt"
    steps, minutes = settings.teacher_steps, settings.teacher_minutes
    log(f"training the NeRF teacher {depth}x{width} (64 + 128 samples) for "
         f"{f'{steps} steps' if steps else f'{minutes} min'}")
    metrics = train_teacher(ctx.dataset, model_type="nerf", out_path=path, steps=steps,
                            minutes=minutes, batch_rays=256 if settings.quick else None,
                            seed=settings.seed, log=lambda m: log("   " + m),
                            config={"depth": depth, "width": width},
                            eval_every=max(1, steps // 5) if steps else 200, eval_views=1,
                            eval_stride=8, final_eval_stride=1 if settings.quick else 4,
                            checkpoint_every_s=600.0)
    return load_teacher(path), {"source": "trained here", "trained_here": True,
                                "steps": metrics["steps"],
                                "train_seconds": metrics["train_seconds"],
                                "psnr_torch": metrics.get("psnr_test")}


def bench_nerf_teacher(teacher, info: dict, ctx: SweepContext) -> list[dict]:
    """Rows for the NeRF teacher exported with 64 coarse samples and with 64 + 128 (none
    without a teacher: --no-nerf-teacher)."""
    from nerdf.export.errors import ExportError
    from nerdf.export.onnx_export import export_teacher

    rows = []
    if teacher is None:
        return rows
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
        path = ctx.models / f"teacher_nerf_{label.replace('+', '_')}.onnx"
        log(f"NeRF teacher {label} samples: export and measure")
        try:
            report = export_teacher(module, path, bench=False, n_parity_rays=1024)
            row["parity_max_abs"] = report["parity_max_abs"]
            _measure_point(row, path, ctx, ctx.teacher_chunk, ctx.teacher_fps_rays,
                           fps_frames=1, repeats=min(2, ctx.repeats))
        except ExportError as err:
            row["status"] = f"export failed: {_one_line(err, 400)}"
        rows.append(row)
        log(f"   {_row_summary(row)}")
    return rows


def bench_grid_teacher(ctx: SweepContext) -> dict:
    """Try to export the grid teacher (--teacher when it is one, else an untrained one of this
    scene: whether a graph exports does not depend on its weights)."""
    from nerdf.export.onnx_export import export_module
    from nerdf.train.grid_teacher import GridTeacher

    given = ctx.given_teacher
    trained = given is not None and type(given).__name__ == "GridTeacher"
    grid = given if trained else GridTeacher({}, ctx.scene)
    row = _point("grid teacher", f"{grid.config.get('n_samples', '?')} samples", None, None, None,
                 params=int(grid.n_params()), trained=trained)
    meta = {"head": "nerf", "scene": ctx.scene, "model": {"type": "grid", **dict(grid.config)},
            "flops_per_ray": 0}
    path = ctx.models / "teacher_grid.onnx"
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
    _measure_point(row, path, ctx, ctx.teacher_chunk, ctx.teacher_fps_rays, fps_frames=1)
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


# --------------------------------------------------------------------------- the run


def _load(options: SweepOptions, settings: SweepSettings) -> SweepContext:
    """Dataset, cameras and teachers into a context dict."""
    from nerdf.train.held_out import held_out_views
    from nerdf.train.scene_spec import BuiltinOptions, load_scene
    from nerdf.train.teachers import load_teacher

    if not options.scene and not Path(options.data).is_dir():
        raise BenchError(f"{options.data}: dataset folder not found")
    w, h = settings.scene_size
    loaded = load_scene(options.scene or options.data, factor=options.factor, log=log,
                        builtin_options=BuiltinOptions(options.cache, settings.scene_views, w, h,
                                                       settings.seed))
    dataset, analytic, source = loaded.dataset, loaded.analytic, loaded.source
    train_cams, _ = dataset.subset("train")
    test_cams = held_out_views(dataset, source).cameras
    scored = held_out_views(dataset, source, options.eval_views or None)
    w, h = settings.size
    given = load_teacher(options.teacher) if options.teacher else None
    return SweepContext(
        dataset=dataset, scene=dataset.scene, source=source, train_cams=train_cams,
        eval_cams=scored.cameras, eval_images=scored.images, eval_depths=scored.depths,
        fps_cams=[c.resized(w, h) for c in test_cams[:settings.fps_frames]],
        analytic=analytic, given_teacher=given)


def _reference_config(settings: SweepSettings):
    d, w, k = PAPER_DEFAULT
    depth = min(settings.depths, key=lambda v: abs(v - d))
    width = min(settings.widths, key=lambda v: abs(math.log(v / w)))
    return depth, width, min(settings.ks, key=lambda v: abs(v - k))


def _precision_and_providers(ref_row: dict, ctx: SweepContext, options: SweepOptions) -> dict:
    """int8 copy and OpenVINO EP of the reference NeRDF, timed interleaved with its fp32 CPU run."""
    import onnxruntime as ort

    from nerdf.runtime.model import NerdfModel

    out: dict[str, dict] = {"int8": {}, "openvino": {}}
    fp32_path = ctx.out / ref_row["onnx"]
    int8_path = fp32_path.with_name(fp32_path.name[:-5] + ".int8.onnx")
    models = {"fp32": NerdfModel.open(fp32_path, "cpu", ctx.threads)}
    quality = {"fp32": {"psnr": ref_row["psnr"], "ssim": ref_row["ssim"]}}
    if int8_path.is_file():
        models["int8"] = NerdfModel.open(int8_path, "cpu", ctx.threads)
        quality["int8"] = evaluate_model(models["int8"], ctx.eval_cams, ctx.eval_images,
                                         options.chunk)
    else:
        out["int8"] = {"status": f"no int8 copy was written ({ref_row.get('status')})"}
    if "OpenVINOExecutionProvider" in ort.get_available_providers():
        try:
            models["openvino"] = NerdfModel.open(fp32_path, "openvino", ctx.threads)
            quality["openvino"] = evaluate_model(models["openvino"], ctx.eval_cams,
                                                 ctx.eval_images, options.chunk)
        except Exception as err:  # a provider that fails to start is a result, not a crash
            out["openvino"] = {"status": f"OpenVINO EP failed: {_one_line(err)}"}
    else:
        out["openvino"] = {"status": "not installed (onnxruntime has no OpenVINOExecutionProvider;"
                                     " the onnxruntime-openvino wheel provides it)"}
    timing = measure_fps(models, frame_rays(ctx.fps_cams, options.fps_rays), ctx.repeats,
                         options.chunk)
    for name in models:
        if name == "fp32":
            continue
        out[name] = {"model": ref_row["size"], "fps": timing[name]["fps"],
                     "fps_fp32": timing["fp32"]["fps"], "psnr": quality[name]["psnr"],
                     "ssim": quality[name]["ssim"], "psnr_fp32": quality["fp32"]["psnr"],
                     "file": str((int8_path if name == "int8" else fp32_path).relative_to(ctx.out)),
                     "mb": (int8_path if name == "int8" else fp32_path).stat().st_size / 1e6,
                     "provider": models[name].providers[0]}
    return out


def run(options: SweepOptions, settings: SweepSettings) -> int:
    """The speed/accuracy sweep (or, with options.ablations, the paper's tables) with
    ``settings`` (bench.cli.settings_from_args); writes OUTDIR/bench.json, bench.md and
    psnr_vs_fps.png."""
    import torch

    t_start = time.monotonic()
    if options.threads:
        torch.set_num_threads(options.threads)
    threads = options.threads or torch.get_num_threads()
    settings = dataclasses.replace(settings, threads=threads)   # bench.json records them
    out = options.output
    out.mkdir(parents=True, exist_ok=True)
    models_dir = out / "models"
    models_dir.mkdir(exist_ok=True)
    load_start = [round(v, 2) for v in os.getloadavg()]

    ctx = _load(options, settings)
    ctx = dataclasses.replace(ctx, out=out, models=models_dir, threads=threads,
                              repeats=settings.repeats, teacher_chunk=options.teacher_chunk,
                              teacher_fps_rays=options.teacher_fps_rays)
    log(f"{ctx.source}: {len(ctx.train_cams)} train / {len(ctx.eval_cams)} held-out "
         f"views; FPS at {settings.size[0]}x{settings.size[1]}, {threads} threads")

    if options.ablations:
        return run_ablation_study(options, settings, ctx, t_start)
    teacher, teacher_info = nerf_teacher(ctx, settings, options)
    distill_from = _choose_distill_teacher(ctx, teacher, options)
    vm = _vm_spec(ctx, settings)
    points, students, reference_student, reference_row = _bench_students(
        ctx, settings, options, distill_from, vm)

    teacher_rows = bench_nerf_teacher(teacher, teacher_info, ctx)
    points += teacher_rows
    log("grid teacher: trying the export")
    grid_row = bench_grid_teacher(ctx)
    points.append(grid_row)
    log(f"   {_row_summary(grid_row)}")

    stages, precision = _bench_reference(reference_student, reference_row, ctx, settings,
                                         options, points)
    right = right_sized(points)
    if right is not None and settings.upsample:
        base = next(i for i, p in enumerate(points) if p is right)
        log(f"frame models of the right-sized NeRDF {right['size']}: upsample "
            f"{', '.join(map(str, settings.upsample))}")
        points += bench_frame_models(students[base], right, ctx, settings, options)
    log("timing every student again, interleaved")
    retime_interleaved(points, ctx, options)
    right = right_sized(points)
    ratios, notes = compute_ratios(points, stages, precision,
                                   teacher_rows[-1] if teacher_rows else None)
    result = {
        **_run_header(options, settings, ctx, distill_from),
        "machine": _machine(load_start),
        "methods": [asdict(m) for m in sweep_methods(settings, vm)],
        "points": points,
        "right_sized": right,
        "right_size_rule": f"cheapest NeRDF by FLOPs per ray within {RIGHT_SIZE_TOL_DB} dB of "
                           "the best NeRDF PSNR",
        "reference_point": reference_row,
        "stages": stages, "precision": precision, "teacher": teacher_info,
        "ratios": ratios, "ratio_notes": notes,
        "planes_vs_paper": planes_vs_paper(points),
        "frontier": frontier(points),
        "seconds": round(time.monotonic() - t_start, 1),
    }
    write_text_atomic(out / "bench.json", json.dumps(result, indent=2, default=json_default))
    write_markdown(out / "bench.md", result)
    write_plot(out / "psnr_vs_fps.png", result)
    log(f"wrote {out / 'bench.json'}, bench.md, psnr_vs_fps.png in {result['seconds']:.0f} s")
    if right:
        print(f"right-sized NeRDF: {right['size']} ({right['psnr']:.2f} dB, "
              f"{right['fps']:.3g} FPS, {right['flops_per_ray']:,} FLOPs/ray)")
    for k in RATIO_KEYS:
        print(f"{k}: {fmt(ratios[k], '.3g')}  ({notes[k]})")
    return 0


def _choose_distill_teacher(ctx: SweepContext, teacher, options: SweepOptions) -> str:
    """Set ctx.distill_teacher: a built-in scene's analytic field, else --teacher, else the NeRF
    teacher trained in this run. Returns what it is, in words (bench.json's distilled_from)."""
    if ctx.analytic is not None:
        ctx.distill_teacher = ctx.analytic
        return f"the analytic field of {ctx.source}"
    if ctx.given_teacher is not None:
        ctx.distill_teacher = ctx.given_teacher
        return f"--teacher {options.teacher}"
    if teacher is None:
        raise BenchError("--no-nerf-teacher leaves nothing to distil from: give --teacher T")
    ctx.distill_teacher = teacher
    return "the NeRF teacher trained in this run"


def _vm_spec(ctx: SweepContext, settings: SweepSettings) -> VmSpec | None:
    """The distillation teacher's own tables for the capture (NeRDF+vm, NeLF+vm), when it is a
    grid teacher and --no-vm was not given; else None."""
    teacher = ctx.distill_teacher
    if not settings.vm or getattr(teacher, "config", {}).get("type") != "grid":
        return None
    from nerdf.train.teacher_features import default_vm_student

    vm, n_points = default_vm_student(teacher, ctx.scene.kind, ctx.dataset.width,
                                      ctx.dataset.height)
    return VmSpec(vm, n_points)


def _bench_students(ctx: SweepContext, settings: SweepSettings, options: SweepOptions,
                    distill_from: str, vm: VmSpec | None = None
                    ) -> tuple[list[dict], dict[int, Any], Any, dict | None]:
    """Every student of the sweep, distilled, exported, scored and timed; the reference NeRDF
    (closest to the paper's size) also gets an int8 copy.

    Returns:
        (their rows, {row index: NeRDF student}, the reference student, its row).
    """
    ref_dwk = _reference_config(settings)
    configs = sweep_configs(settings, vm)
    points: list[dict] = []
    students: dict[int, Any] = {}
    reference_student, reference_row = None, None
    for i, (method, cfg) in enumerate(configs, 1):
        is_ref = method is NERDF and (cfg.depth, cfg.width, cfg.n_fourier) == ref_dwk
        log(f"[{i}/{len(configs)}] {method.name} {method.label(cfg)}: distil from "
             f"{distill_from}, export{' (+ int8)' if is_ref else ''}, measure")
        row, student = bench_student(method, cfg, ctx, settings, options, int8=is_ref)
        row["reference"] = is_ref
        if method is NERDF:
            students[len(points)] = student
        points.append(row)
        log(f"   {_row_summary(row)}")
        if is_ref:
            reference_student, reference_row = student, row
    return points, students, reference_student, reference_row


def _bench_reference(student, row: dict | None, ctx: SweepContext, settings: SweepSettings,
                     options: SweepOptions, points: list[dict]) -> tuple[dict, dict]:
    """Profile the reference NeRDF (stages, GEMM ceiling, PyTorch eager) and measure its int8
    copy and providers, appending a row to ``points`` for each of those measured.

    Returns:
        (stages, precision), each a status alone when the reference was not exported.
    """
    from nerdf.bench import profiling

    stages: dict[str, Any] = {"status": "the reference NeRDF was not exported"}
    precision: dict[str, dict] = {"int8": {"status": "the reference NeRDF was not exported"},
                                  "openvino": {"status": "the reference NeRDF was not exported"}}
    if row is None or row["status"] != "ok":
        return stages, precision
    log(f"profiling the reference NeRDF {row['size']} (stages, GEMM ceiling, PyTorch eager)")
    fr = frame_rays(ctx.fps_cams[:1])[0]
    try:
        stages = profiling.stage_breakdown(ctx.out / row["onnx"], student, fr["rays_o"],
                                           fr["rays_d"], ctx.threads, options.chunk,
                                           settings.repeats, settings.gemm_rows)
        stages["model"] = f"NeRDF {row['size']}"
    except ValueError as err:
        stages = {"status": f"profiling failed: {_one_line(err)}"}
    log("int8 and providers of the reference NeRDF")
    precision = _precision_and_providers(row, ctx, options)
    for name, v in precision.items():
        if v.get("fps"):
            points.append(_point(f"NeRDF {'int8' if name == 'int8' else 'OpenVINO'}",
                                 row["size"], row["depth"], row["width"], row["K"],
                                 params=row["params"], mb=v["mb"],
                                 flops_per_ray=row["flops_per_ray"], psnr=v["psnr"],
                                 ssim=v["ssim"], fps=v["fps"], provider=v["provider"],
                                 onnx=v["file"], encoding=row.get("encoding")))
    return stages, precision


def _machine(load_start: list[float]) -> dict[str, Any]:
    """bench.json's machine: CPUs, platform, library versions, the load before and now."""
    import onnxruntime as ort
    import torch

    return {"cpus": os.cpu_count(), "platform": platform.platform(),
            "processor": platform.processor(), "onnxruntime": ort.__version__,
            "cpu_model": cpu.cpu_model(), "cpu_flags": cpu.cpu_flags(),
            "physical_cores": cpu.physical_cores(),
            "torch": torch.__version__, "numpy": np.__version__,
            "load_start": load_start, "load_end": [round(v, 2) for v in os.getloadavg()]}


def _run_header(options: SweepOptions, settings: SweepSettings, ctx: SweepContext,
                distill_from: str) -> dict[str, Any]:
    """The keys every bench.json starts with: command, scene, teacher, settings, budget, eval."""
    return {
        "version": 1,
        "command": options.command,
        "scene": ctx.source, "distilled_from": distill_from,
        "settings": settings.to_dict(),
        "budget": (f"{settings.steps} steps" if settings.steps else
                   f"{settings.minutes} min") + f", batch {settings.batch} rays",
        "eval": {"views": len(ctx.eval_cams),
                 "size": f"{ctx.eval_cams[0].width}x{ctx.eval_cams[0].height}"},
    }


def run_ablation_study(options: SweepOptions, settings: SweepSettings, ctx: SweepContext,
                       t_start: float) -> int:
    """--ablations: distil every variant of bench/ablations.py and write its tables."""
    from nerdf.bench import ablations
    from nerdf.train.student import StudentConfig

    if ctx.analytic is not None:
        ctx.distill_teacher, distill_from = ctx.analytic, f"the analytic field of {ctx.source}"
    elif ctx.given_teacher is not None:
        ctx.distill_teacher, distill_from = ctx.given_teacher, f"--teacher {options.teacher}"
    else:
        raise BenchError("--ablations on a dataset needs --teacher (a trained teacher checkpoint)")
    depth, width = settings.ablation_size
    base = StudentConfig(head="fourier", depth=depth, width=width,
                         n_fourier=min(settings.ks, key=lambda k: abs(k - PAPER_DEFAULT[2])))

    def distil(cfg, overrides, path):
        metrics, _ = _distill_one(cfg, ctx, settings, path, overrides)
        log(f"   {metrics['held_out'].get('psnr', float('nan')):.2f} dB in "
             f"{metrics['wall_seconds']:.0f} s")
        return metrics

    study = ablations.run_ablations(base, distil, ctx.models, log)
    result = {**_run_header(options, settings, ctx, distill_from),
              "ablations": study, "seconds": round(time.monotonic() - t_start, 1)}
    out = ctx.out
    write_text_atomic(out / "bench.json", json.dumps(result, indent=2, default=json_default))
    lines = [f"# nerdf-bench --ablations: {ctx.source}", "",
             f"`{result['command']}`", "", f"Distilled from {distill_from}; {result['budget']}; "
             f"{result['eval']['views']} held-out views at {result['eval']['size']}.", ""]
    write_text_atomic(out / "bench.md", "\n".join(lines + ablations.markdown(study)) + "\n")
    log(f"wrote {out / 'bench.json'} and bench.md in {result['seconds']:.0f} s")
    for r in study["rows"]:
        print(f"table {r['table']}: {r['name']}: {fmt(r['psnr'], '.2f')} dB")
    return 0
