"""``nerdf-bench DATA --suite training -o OUT``: held-out PSNR against CPU-minutes for the teacher,
NeRDF and NeLF on one capture, one chart (training.png) and its figures (training.json, .md).

The speed/accuracy chart of nerdf-bench covers rendering; this one covers training. Each model
records held-out PSNR as it trains; the x axis is the CPU time of the process that trains it (the
teacher's, then each student's with its teacher thread), so a machine shared with other jobs
does not flatter or punish a curve. The students start where the teacher ended: a student cannot
begin before its teacher exists, so its curve is drawn at the teacher's CPU-minutes plus its own.

    teacher (grid, --teacher-minutes of CPU time)  --or--  --teacher T (its recorded curve)
    NeRDF and NeLF students of the same size, grid and budget (--minutes / --steps each)

The periodic points are on the first --eval-views held-out views (the teacher's at every 4th
pixel, as its trainer records them); the final figures in the table are on every held-out view
at every pixel.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

from nerdf.bench.tables import markdown_table
from nerdf.runtime.files import write_text_atomic

HEADS = (("fourier", "NeRDF"), ("rgb", "NeLF"))
POINTS = 10   # periodic evaluations per student run
# --quick (the test suite): a teacher grid sized for a 32x24 scene, not for a 504x378 capture.
QUICK_TEACHER = {"res_init": [24, 24, 12], "res_final": [48, 48, 24], "occ_res": [32, 32, 32]}


def _teacher_curve(metrics: dict) -> list[dict]:
    """The grid trainer's CPU-clock curve [[cpu_s, step, psnr], ...] as points."""
    rows = metrics.get("curve_cpu") or metrics.get("curve") or []
    return [{"cpu_minutes": round(r[0] / 60.0, 3), "step": int(r[1]), "psnr": float(r[2])}
            for r in rows]


def _student_curve(metrics: dict, offset_minutes: float) -> list[dict]:
    """A student's history as points, its CPU-minutes counted from ``offset_minutes``."""
    return [{"cpu_minutes": round(offset_minutes + h.get("cpu_seconds", h["seconds"]) / 60.0, 3),
             "step": int(h["step"]), "psnr": float(h["psnr"])} for h in metrics["history"]]


def _finished(path: Path, cfg) -> dict | None:
    """The metrics of a finished student at ``path`` whose head, size and grid match ``cfg``
    (``--resume``), else None. Other settings (budget, lr, K) are the run's own and recorded."""
    side = path.with_name(path.name + ".metrics.json")
    if not side.exists():
        return None
    metrics = json.loads(side.read_text())
    done = metrics.get("config", {}).get("student", {})
    same = all(done.get(k) == getattr(cfg, k) for k in ("head", "depth", "width", "grid"))
    return metrics if same and metrics.get("history") else None


def _student_budget(args) -> tuple[int, int, int | None]:
    """(depth, width, steps) of the students: --student-size and --steps, else the defaults of
    a full or a --quick run (steps None: --minutes alone bounds them)."""
    from nerdf.bench.cli import parse_size
    from nerdf.bench.methods import BenchError

    quick = args.quick
    depth, width = parse_size(args.student_size or ("2x32" if quick else "4x256"),
                              "--student-size")
    steps = args.steps if args.steps is not None else (None if args.minutes else
                                                       (30 if quick else 4000))
    if steps is not None and steps < 1:
        raise BenchError(f"--steps must be >= 1, got {steps}")
    return depth, width, steps


def _load_dataset(args, log: Callable[[str], None]):
    """The capture, or the built-in scene generated at --scene-size (smaller under --quick)."""
    from nerdf.bench.cli import parse_size
    from nerdf.train import builtin
    from nerdf.train.scene_spec import BuiltinOptions, load_scene

    quick = args.quick
    w, h = parse_size(args.scene_size or ("32x24" if quick else "128x96"), "--scene-size")
    loaded = load_scene(args.data or args.scene, factor=args.factor,
                        builtin_options=BuiltinOptions(args.cache or builtin.DEFAULT_CACHE,
                                                       args.scene_views or (10 if quick else 30),
                                                       w, h, args.seed), log=log)
    return loaded.dataset


def _teacher(args, out: Path, dataset, log: Callable[[str], None]) -> tuple[Path, dict]:
    """(the teacher's checkpoint, its metrics): --teacher's with its recorded curve, else a grid
    teacher trained here on the CPU clock for --teacher-minutes / --teacher-steps."""
    from nerdf.train.checkpoint import load_checkpoint
    from nerdf.train.teacher_training import train_teacher

    quick = args.quick
    if args.teacher:
        teacher_path = Path(args.teacher)
        teacher_metrics = load_checkpoint(teacher_path, kind="teacher").get("metrics") or {}
        side = teacher_path.with_name(teacher_path.name + ".metrics.json")
        if side.exists():
            teacher_metrics = json.loads(side.read_text())
        log(f"teacher: {teacher_path} (its recorded curve)")
        return teacher_path, teacher_metrics
    teacher_path = out / "teacher.pt"
    budget = {"steps": args.teacher_steps or (60 if quick else None),
              "minutes": args.teacher_minutes if args.teacher_minutes or quick else 30.0}
    if budget["steps"] is None and budget["minutes"] is None:
        budget["minutes"] = 30.0
    log(f"teacher: training a grid teacher ({budget})")
    teacher_metrics = train_teacher(dataset, "grid", teacher_path, clock="cpu", seed=args.seed,
                                    log=log, eval_every=max(1, (budget["steps"] or 0) // 10)
                                    if budget["steps"] else None,
                                    config=QUICK_TEACHER if quick else None, **budget)
    return teacher_path, teacher_metrics


def _student_configs(args, head: str, depth: int, width: int, grid: str,
                     vm_student: tuple[dict, int] | None, steps: int | None):
    """(StudentConfig, DistillConfig) of one student: its head at the shared size, grid and
    budget, POINTS periodic evaluations."""
    from nerdf.train.distill import DistillConfig
    from nerdf.train.student import ENCODING_DEFAULTS, GRID_LR_SCALES, StudentConfig

    encoding = dict(ENCODING_DEFAULTS[grid])
    vm = None
    if vm_student is not None:   # (vm config, path points): teacher_features.default_vm_student
        vm, encoding["n_points"] = vm_student
    cfg = StudentConfig(head=head, depth=depth, width=width, grid=grid, vm=vm,
                        grid_lr_scale=GRID_LR_SCALES[grid], **encoding)
    dcfg = DistillConfig(steps=steps, minutes=args.minutes, batch_rays=args.batch or
                         (256 if args.quick else 2048), eval_every=max(1, (steps or 2000) // POINTS),
                         eval_views=args.eval_views or 2, checkpoint_every=0, seed=args.seed,
                         bank_max_uses=args.bank_max_uses)
    return cfg, dcfg


def _student_series(metrics: dict, teacher_cpu_min: float) -> dict:
    """One student's series: its curve from the teacher's CPU-minutes on, and its final figures."""
    held = metrics["held_out"]
    return {"curve": _student_curve(metrics, teacher_cpu_min),
            "final_psnr": held["psnr"], "ssim": held["ssim"],
            "disparity_error_vs_teacher": held.get("disparity_error_vs_teacher"),
            "steps": metrics["steps"], "cpu_minutes": round(
                metrics["cpu_seconds"] / 60.0, 2),
            "wall_minutes": round(metrics["wall_seconds"] / 60.0, 2)}


def _write_outputs(out: Path, result: dict, log: Callable[[str], None]) -> None:
    """Write training.json, training.md and training.png into ``out``; returns nothing."""
    write_text_atomic(out / "training.json", json.dumps(result, indent=1))
    write_text_atomic(out / "training.md", _markdown(result))
    _plot(out / "training.png", result)
    log(f"wrote {out / 'training.png'}, training.json and training.md")


def run_training(args, log: Callable[[str], None]) -> int:
    """Train (or load) the teacher, distil NeRDF and NeLF, and write the chart and its figures;
    returns the exit status (0)."""
    import torch

    from nerdf.bench.methods import BenchError
    from nerdf.runtime import cpu
    from nerdf.train.distill import HeldOut, distill
    from nerdf.train.teacher_features import default_vm_student
    from nerdf.train.teachers import load_teacher

    if bool(args.data) == bool(args.scene):
        raise BenchError("give a dataset folder or --scene builtin:forward|orbit (exactly one)")
    depth, width, steps = _student_budget(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    dataset = _load_dataset(args, log)
    train_cams, train_images = dataset.subset("train")
    test_cams, test_images = dataset.subset("test")
    started = time.monotonic()

    teacher_path, teacher_metrics = _teacher(args, out, dataset, log)
    teacher = load_teacher(teacher_path)
    teacher_cpu_min = float(teacher_metrics.get("train_cpu_seconds")
                            or teacher_metrics.get("train_seconds") or 0.0) / 60.0
    grid = args.student_grid or ("vm" if getattr(teacher, "config", {}).get("type") == "grid"
                                 else "planes")
    vm_student = (default_vm_student(teacher, dataset.scene.kind, dataset.width, dataset.height)
                  if grid == "vm" else None)
    series: dict[str, Any] = {"teacher": {"curve": _teacher_curve(teacher_metrics),
                                          "final_psnr": teacher_metrics.get("psnr_test"),
                                          "cpu_minutes": round(teacher_cpu_min, 2)}}
    for head, name in HEADS:
        cfg, dcfg = _student_configs(args, head, depth, width, grid, vm_student, steps)
        path = out / f"{name.lower()}.pt"
        metrics = _finished(path, cfg) if args.resume else None
        if metrics is not None:
            log(f"{name}: keeping the finished run {path}")
        else:
            log(f"{name}: D{depth} W{width} grid={grid}, "
                f"{f'{args.minutes} min' if args.minutes else f'{steps} steps'}")
            metrics, _ = distill(teacher, train_cams, HeldOut(test_cams, test_images),
                                 dataset.scene, cfg, dcfg, path, log=log)
        series[name] = _student_series(metrics, teacher_cpu_min)
    result = {"data": str(args.data or args.scene), "student": {"depth": depth, "width": width,
                                                                 "grid": grid},
              "series": series, "machine": cpu.describe(), "threads": torch.get_num_threads(),
              "wall_seconds": round(time.monotonic() - started, 1)}
    _write_outputs(out, result, log)
    return 0


def _markdown(result: dict) -> str:
    s, m = result["series"], result["machine"]
    lines = [f"# Training: held-out PSNR against CPU-minutes ({result['data']})", "",
             f"CPU: {m['cpu_model']} (flags: {', '.join(k for k, v in m['cpu_flags'].items() if v) or 'none of note'}), "
             f"{result['threads']} threads. Students D{result['student']['depth']} "
             f"W{result['student']['width']}, grid {result['student']['grid']}.", ""]
    t = s["teacher"]
    rows = [["teacher", t["cpu_minutes"], t["curve"][-1]["step"] if t["curve"] else "",
             f"{t['final_psnr']:.2f}", "", ""] if t["final_psnr"] is not None else
            ["teacher", t["cpu_minutes"], "", "", "", ""]]
    for _, name in HEADS:
        r = s[name]
        disp = r["disparity_error_vs_teacher"]
        rows.append([name, f"+{r['cpu_minutes']}", r["steps"], f"{r['final_psnr']:.2f}",
                     f"{r['ssim']:.3f}", "" if disp is None else f"{disp:.4f}"])
    lines += markdown_table(["model", "CPU-minutes", "steps", "held-out PSNR dB", "SSIM",
                             "disparity error vs teacher"], rows)
    return "\n".join(lines) + "\n"


def _plot(path: Path, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nerdf.runtime.files import atomic_write

    fig, ax = plt.subplots(figsize=(7, 4.5))
    styles = {"teacher": ("k", "o"), "NeRDF": ("tab:blue", "s"), "NeLF": ("tab:orange", "^")}
    for name, series in result["series"].items():
        curve = series["curve"]
        if not curve:
            continue
        colour, marker = styles[name]
        ax.plot([p["cpu_minutes"] for p in curve], [p["psnr"] for p in curve], color=colour,
                marker=marker, markersize=4, label=name)
    ax.set_xlabel("CPU-minutes (students start where their teacher ended)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title(f"Training speed against quality: {Path(result['data']).name}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), suffix=".png")
    plt.close(fig)
