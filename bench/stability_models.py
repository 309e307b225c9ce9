"""The models of one stability run (a case at a seed): the NeRF teacher trained on the case's
training views, NeRDF and NeLF distilled from it and exported (fp32 + int8), and on built-in cases
the same students distilled from the exact analytic field.

A run's folder keeps a marker (train.json, train_exact.json) holding train_key once everything in
it trained and exported: a later suite with the same key reuses the models and only scores them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Callable

from nerdf.bench.report import json_default
from nerdf.bench.stability_cases import STUDENTS, Case, StabilitySettings
from nerdf.runtime.files import write_text_atomic


def train_key(case: Case, seed: int, settings: StabilitySettings, n_train: int) -> dict[str, Any]:
    """Everything the trained models of one case and seed depend on (not how they are scored)."""
    keys = ("teacher", "teacher_steps", "teacher_batch", "student", "student_samples", "steps",
            "batch", "scene_size", "scene_views", "orbit_views", "factor")
    return json.loads(json.dumps({"case": dataclasses.asdict(case), "seed": seed,
                                  "n_train": n_train, **{k: getattr(settings, k) for k in keys}}))


def _reusable(marker: Path, key: dict, files) -> dict | None:
    """The training record in ``marker`` when it was written for ``key`` and ``files`` exist."""
    if not marker.is_file() or not all(Path(p).is_file() for p in files):
        return None
    saved = json.loads(marker.read_text())
    return saved["training"] if saved.get("key") == key else None


def _mark_trained(marker: Path, key: dict, training: dict) -> None:
    write_text_atomic(marker, json.dumps({"key": key, "training": training},
                                         default=json_default))


def train_models(case: Case, seed: int, settings: StabilitySettings, dataset, folder: Path,
                 log: Callable[[str], None] = lambda m: None) -> tuple[dict, Any, dict[str, Path]]:
    """The NeRF teacher, then NeRDF and NeLF distilled from it and exported (fp32 + int8).

    A folder whose train.json equals this run's train_key (written once everything trained and
    exported) is reused as it is: rescoring with other evaluation cameras costs no training.

    Returns:
        (training record per model, the teacher, {method: onnx path}).
    """
    from nerdf.train.teachers import load_teacher

    key = train_key(case, seed, settings, len(dataset.split["train"]))
    names = {"NeRDF": "nerdf", "NeLF": "nelf"}
    onnx = {m: folder / f"{n}{ext}" for m0, n in names.items()
            for m, ext in ((m0, ".onnx"), (f"{m0} int8", ".int8.onnx"))}
    marker = folder / "train.json"
    kept = _reusable(marker, key, onnx.values())
    if kept is not None:
        log(f"   reusing the models trained in {folder} (train.json matches)")
        return kept, load_teacher(folder / "teacher.pt"), onnx

    marker.unlink(missing_ok=True)
    training: dict[str, Any] = {"teacher": _train_teacher(seed, settings, dataset, folder)}
    if not training["teacher"]["finite"]:
        return training, None, {}
    teacher = load_teacher(folder / "teacher.pt")

    done: dict[str, Path] = {}
    for method, head in STUDENTS.items():
        training[method], paths = distil_and_export(head, teacher, dataset, settings, seed,
                                                    folder / names[method], int8=True)
        done.update({m: p for m, p in ((method, paths.get("fp32")),
                                       (f"{method} int8", paths.get("int8"))) if p})
    if done.keys() == onnx.keys():
        _mark_trained(marker, key, training)
    return training, teacher, done


def _train_teacher(seed: int, settings: StabilitySettings, dataset, folder: Path) -> dict[str, Any]:
    """Train the suite's NeRF teacher into ``folder``/teacher.pt. Returns its training record:
    finite True once it finished (a non-finite loss raises inside, recorded as failed)."""
    from nerdf.train.teacher_training import TeacherTrainingError, train_teacher

    t0 = time.monotonic()
    try:
        metrics = train_teacher(dataset, "nerf", folder / "teacher.pt",
                                steps=settings.teacher_steps, batch_rays=settings.teacher_batch,
                                seed=seed, log=lambda m: None, config=dict(settings.teacher),
                                eval_every=settings.teacher_steps, eval_views=1, eval_stride=4,
                                final_eval_stride=4, checkpoint_every_s=600.0)
    except TeacherTrainingError as err:          # raised on a non-finite loss, among others
        return {"status": f"failed: {err}", "finite": False}
    # finished = the loss was finite at every step (a non-finite one raises above)
    return {"status": "ok", "finite": True, "steps": metrics["steps"],
            "seconds": round(time.monotonic() - t0, 1)}


def distil_and_export(head: str, teacher, dataset, settings: StabilitySettings, seed: int, stem: Path,
                      int8: bool) -> tuple[dict[str, Any], dict[str, Path]]:
    """Distil one student (the suite's size and budget) from ``teacher`` on the dataset's
    training cameras and export it to ``stem``.onnx (and .int8.onnx). Returns (training record,
    {"fp32": path, "int8": path} of what was written)."""
    from nerdf.export.errors import ExportError
    from nerdf.export.onnx_export import export_student
    from nerdf.train.distill import DistillConfig, HeldOut, TrainingError, distill
    from nerdf.train.student import StudentConfig

    depth, width, k = settings.student
    cfg = StudentConfig(head=head, depth=depth, width=width, n_samples=settings.student_samples,
                        **({"n_fourier": k} if head == "fourier" else {}))
    steps = settings.steps
    dcfg = DistillConfig(steps=steps, batch_rays=settings.batch,
                         warmup_steps=max(1, min(100, steps // 10)), eval_every=0,
                         checkpoint_every=0, seed=seed)
    train_cams, _ = dataset.subset("train")
    held = HeldOut(*dataset.subset("test"))
    t0 = time.monotonic()
    try:
        m, student = distill(teacher, train_cams, held, dataset.scene, cfg, dcfg,
                             stem.with_suffix(".pt"))
    except TrainingError as err:          # raised on a non-finite loss
        return {"status": f"failed: {err}", "finite": False}, {}
    record = {"status": "ok", "finite": math.isfinite(m["final_loss"]),
              "final_loss": m["final_loss"], "steps": m["steps"],
              "grad_norm_max": m.get("grad_norm_max"), "clipped_steps": m.get("clipped_steps"),
              "seconds": round(time.monotonic() - t0, 1)}
    path = stem.with_suffix(".onnx")
    try:
        export_student(student.eval(), path, int8=int8, bench=False, held_out_rays=held)
    except ExportError as err:
        record["export"] = f"failed: {err}"
        return record, {}
    paths = {"fp32": path}
    if int8 and path.with_suffix(".int8.onnx").is_file():
        paths["int8"] = path.with_suffix(".int8.onnx")
    return record, paths


def train_exact_students(case: Case, seed: int, settings: StabilitySettings, dataset, analytic, folder: Path,
                         log: Callable[[str], None] = lambda m: None
                         ) -> tuple[dict, dict[str, Path]]:
    """NeRDF and NeLF distilled from the exact analytic field instead of the trained teacher: what
    each student fails at by itself, with no teacher error to inherit (built-in forward and
    orbit cases). Reused like train_models, through train_exact.json."""
    key = train_key(case, seed, settings, len(dataset.split["train"]))
    onnx = {f"{m} (exact teacher)": folder / f"{n}_exact.onnx"
            for m, n in (("NeRDF", "nerdf"), ("NeLF", "nelf"))}
    marker = folder / "train_exact.json"
    kept = _reusable(marker, key, onnx.values())
    if kept is not None:
        log(f"   reusing the exact-teacher students in {folder}")
        return kept, onnx
    training, done = {}, {}
    for (method, path), head in zip(onnx.items(), STUDENTS.values()):
        training[method], paths = distil_and_export(head, analytic, dataset, settings, seed,
                                                    path.with_suffix(""), int8=False)
        if "fp32" in paths:
            done[method] = paths["fp32"]
    if done.keys() == onnx.keys():
        _mark_trained(marker, key, training)
    return training, done
