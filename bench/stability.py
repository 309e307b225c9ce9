"""``nerdf-bench --suite stability``: where view synthesis breaks, per method, with exact ground truth.

    nerdf-bench --suite stability -o OUTDIR [--quick] [--seeds 3] [--real DATA ...]

Every case runs the whole pipeline per seed, as a user would: a NeRF teacher is trained on the
case's training images, NeRDF and NeLF students of the same size are distilled from it (online view
sampling, VDC for NeRDF), both are exported to ONNX with an int8 copy, and every method renders the
case's evaluation cameras (students through onnxruntime, the teacher in PyTorch):

- ``forward``: the built-in forward-facing scene, all training views. Also scored on extrapolated
  cameras: the mean training pose moved along the principal axes of the training positions to
  0x, 1x, 1.25x, 1.5x, 2x of their extent (and on to 8x, far enough for every method to lose
  3 dB), ground truth rendered from the analytic field;
  each camera's ``pose_risk`` (runtime/pose_stats.py) is recorded, which calibrates the score
  (the risk at which PSNR has dropped by 3 dB against the 0x camera).
- ``sparse-N``: the same scene with only N training views (evenly spaced over the capture).
- ``orbit``: the built-in 360-degree rig (the paper's stated limit).
- ``real:NAME`` (``--real``): a real capture (e.g. ``llff_beer_360``), held-out views only.

On the built-in cases PSNR is also measured inside the region masks of the analytic scene (thin
rod, high-frequency texture, semi-transparent cloud, depth edges; train/scenes.py: region_masks),
computed for every evaluation camera from the exact field. Seeds vary initialisation and sampling
(the scene stays the same); figures are mean and standard deviation over seeds. A training run whose
loss goes non-finite stops with TrainingError: the suite records it as a failed run (the seed study
of training stability) and goes on.

Writes OUTDIR/stability.json, stability.md (with a "where each method fails" section) and the
charts extrapolation.png, sparse.png, regions.png.

This module runs the suite: the cases and their settings are bench/stability_cases.py's, the
models of one run bench/stability_models.py's, what is scored and how bench/stability_views.py's,
the figures over seeds bench/stability_summary.py's and the report bench/stability_report.py's.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from nerdf.bench.report import json_default
from nerdf.bench.stability_cases import (
    Case,
    StabilityError,
    StabilitySettings,
    stability_settings,
    suite_cases,
)
from nerdf.bench.stability_models import train_exact_students, train_models
from nerdf.bench.stability_report import fmt_value, write_charts, write_markdown
from nerdf.bench.stability_summary import (
    FAIL_DB,
    failures,
    risk_at_drop,
    summarise,
    training_stability,
    view_mean,
)
from nerdf.bench.stability_views import evaluation_views, score_view
from nerdf.runtime.files import write_text_atomic


@dataclass
class StabilityContext:
    """Where the suite runs and what it loaded: the models folder, threads, the datasets and
    evaluation views of every case."""

    models: Path
    threads: int
    datasets: dict = field(default_factory=dict)   # case name -> (dataset, analytic or None)
    views: dict = field(default_factory=dict)      # case name -> evaluation views


def _load_case(case: Case, settings: StabilitySettings, cache: Path, log) -> tuple[Any, Any]:
    """(dataset with the case's training split and pose statistics, the exact analytic teacher
    of a built-in case or None)."""
    from nerdf.train.scene_spec import BuiltinOptions, load_scene

    w, h = settings.scene_size
    views = settings.orbit_views if case.source.endswith("orbit") else settings.scene_views
    try:
        loaded = load_scene(case.source, factor=settings.factor, n_train=case.n_train,
                            builtin_options=BuiltinOptions(cache, views, w, h, 0), log=log)
    except ValueError as err:
        raise StabilityError(f"{case.name}: {err}") from None
    return loaded.dataset, loaded.analytic


def _renderers(teacher, onnx: dict[str, Path], threads: int) -> dict[str, Callable]:
    """method -> render(camera) -> rgb [H, W, 3]."""
    import torch

    from nerdf.runtime.model import NerdfModel
    from nerdf.train.evaluation import render_camera

    def teacher_rgb(cam):
        with torch.no_grad():
            return render_camera(lambda o, d: teacher.render(o, d), cam, 4096)["rgb"]

    out: dict[str, Callable] = {"teacher": teacher_rgb}
    for name, path in onnx.items():
        model = NerdfModel.open(path, "cpu", threads)
        out[name] = lambda cam, m=model: m.render_camera(cam, chunk=8192)["rgb"]
    return out


# --------------------------------------------------------------------------- one case, one seed


def run_case(case: Case, seed: int, settings: StabilitySettings, ctx: StabilityContext, log) -> dict[str, Any]:
    """Train (or reuse) the teacher and both students, render and score one case at one seed."""
    dataset, analytic = ctx.datasets[case.name]
    folder = ctx.models / f"{case.name.replace(':', '_')}_seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {"case": case.name, "seed": seed,
                              "n_train": len(dataset.split["train"]), "training": {}, "eval": {}}
    record["training"], teacher, onnx = train_models(case, seed, settings, dataset, folder, log)
    if teacher is None:
        return record
    if analytic is not None and case.n_train is None:
        exact_training, exact_onnx = train_exact_students(case, seed, settings, dataset, analytic,
                                                          folder, log)
        record["training"].update(exact_training)
        onnx.update(exact_onnx)

    if case.name not in ctx.views:         # rendered once per case, scored for every seed
        ctx.views[case.name] = evaluation_views(case, dataset, analytic, settings)
    for method, fn in _renderers(teacher, onnx, ctx.threads).items():
        record["eval"][method] = {
            group: [{**score_view(fn(v["camera"]), v["rgb"], v.get("masks")),
                     **{k: v[k] for k in ("pose_risk", "factor", "direction") if k in v}}
                    for v in items]
            for group, items in ctx.views[case.name].items()}
    return record


# --------------------------------------------------------------------------- the run


def run_stability(args, log: Callable[[str], None]) -> int:
    """The suite (the command's options in ``args``): every case at every seed, then
    stability.json, stability.md and the charts in args.output; prints where each method fails."""
    import torch

    start = time.monotonic()
    settings = stability_settings(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = args.threads or torch.get_num_threads()
    out = Path(args.output)
    (out / "models").mkdir(parents=True, exist_ok=True)
    cases = suite_cases(settings)
    ctx = StabilityContext(out / "models", threads)
    for case in cases:
        ctx.datasets[case.name] = _load_case(case, settings, args.cache, log)
    runs = _run_all(cases, settings, ctx, out / "runs.jsonl", args.resume, log)
    command = " ".join(["nerdf-bench", *(sys.argv[1:] if args.argv is None else args.argv)])
    result = _result(command, settings, threads, cases, runs)
    result["seconds"] = round(time.monotonic() - start, 1)
    write_text_atomic(out / "stability.json", json.dumps(result, indent=2, default=json_default))
    write_markdown(out / "stability.md", result)
    result["charts"] = write_charts(out, result)
    log(f"wrote {out / 'stability.json'}, stability.md, {', '.join(result['charts'])} "
        f"in {result['seconds']:.0f} s")
    for line in result["failures"]:
        print(line.replace("**", ""))
    for m, c in result["calibration"].items():
        print(f"pose_risk at -{FAIL_DB:g} dB, {m}: {fmt_value(c.get('pose_risk'))}")
    return 0


def _run_all(cases: list[Case], settings: StabilitySettings, ctx: StabilityContext,
             journal: Path, resume: bool, log: Callable[[str], None]) -> list[dict]:
    """Every case at every seed, in order; the run records.

    Each finished (case, seed) is appended to ``journal`` at once, so a killed suite loses at most
    the run in progress: ``resume`` keeps the finished ones (same settings only).
    """
    done = _read_journal(journal, settings) if resume else {}
    if not resume:
        journal.unlink(missing_ok=True)
    runs = []
    total = len(cases) * settings.seeds
    for i, (case, seed) in enumerate(((c, s) for c in cases for s in range(settings.seeds)), 1):
        if (case.name, seed) in done:
            runs.append(done[(case.name, seed)])
            log(f"[{i}/{total}] {case.name} seed {seed}: kept from {journal}")
            continue
        t0 = time.monotonic()
        log(f"[{i}/{total}] {case.name} seed {seed}: teacher, NeRDF, NeLF, export, score")
        record = run_case(case, seed, settings, ctx, log)
        runs.append(record)
        with open(journal, "a") as f:
            f.write(json.dumps({"settings": _comparable(settings), "run": record},
                               default=json_default) + "\n")
        psnrs = ", ".join(f"{m} {fmt_value(view_mean(e['test'], 'psnr'))}"
                          for m, e in record["eval"].items())
        log(f"   {psnrs} dB ({time.monotonic() - t0:.0f} s)")
    return runs


def _result(command: str, settings: StabilitySettings, threads: int, cases: list[Case],
            runs: list[dict]) -> dict[str, Any]:
    """stability.json's content (less "seconds"): the runs and what they add up to."""
    summary = summarise(runs, settings.factors)
    calibration = {m: risk_at_drop(e["extrapolation"])
                   for m, e in summary.get("forward", {}).get("methods", {}).items()
                   if "extrapolation" in e}
    result = {
        "version": 1, "suite": "stability", "command": command,
        "settings": settings.to_dict(),
        "threads": threads, "cases": [dataclasses.asdict(c) for c in cases],
        "runs": runs, "summary": summary, "calibration": calibration,
        "training_stability": training_stability(runs),
        "non_finite_views": sum(e["methods"][m]["non_finite_views"] for e in summary.values()
                                for m in e["methods"]),
        "gpu_fp16": _gpu_fp16(),
    }
    result["failures"] = failures(summary, calibration)
    return result


def _gpu_fp16() -> str:
    """Why fp16 on a GPU provider is not among the figures."""
    import onnxruntime as ort

    gpu = [p for p in ("CUDAExecutionProvider", "TensorrtExecutionProvider")
           if p in ort.get_available_providers()]
    return ("not measured: a GPU provider is present but fp16 export is not built "
            f"({', '.join(gpu)})" if gpu else "not measured: this onnxruntime has no GPU provider")

def _comparable(settings: StabilitySettings) -> dict:
    """The settings a finished run depends on, as JSON would give them back."""
    return json.loads(json.dumps(settings.to_dict(), default=json_default))


def _read_journal(path: Path, settings: StabilitySettings) -> dict[tuple[str, int], dict]:
    """Finished runs of an earlier, interrupted suite with the same settings."""
    if not path.is_file():
        return {}
    want, out = _comparable(settings), {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            entry = json.loads(line)
            run = entry["run"]
            key = (run["case"], int(run["seed"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue  # a line cut short by the kill
        if entry.get("settings") != want:
            raise StabilityError(f"--resume: {path} line {n} was run with other settings; "
                                 "rerun without --resume (or with the same options)")
        out[key] = run
    return out
