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
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from nerdf.runtime.cameras import Camera, camera_rays
from nerdf.bench.report import json_default
from nerdf.runtime.files import atomic_write, write_text_atomic

FAIL_DB = 3.0                       # a drop this large (dB) counts as "fails"
TEACHER_GAP_DB = 1.0                # a student this far below its own teacher did not distil it
REGIONS = ("thin", "texture", "transparent", "edge")
STUDENTS = {"NeRDF": "fourier", "NeLF": "rgb"}
METHOD_ORDER = ("teacher", "NeRDF", "NeLF", "NeRDF int8", "NeLF int8",
                "NeRDF (exact teacher)", "NeLF (exact teacher)")


class StabilityError(ValueError):
    """A suite option is invalid; the message names the option."""


@dataclass(frozen=True)
class Case:
    """One suite configuration. ``source`` is "builtin:<rig>" or a dataset folder."""

    name: str
    source: str
    n_train: int | None = None      # keep only this many training views (sparse cases)
    extrapolate: bool = False


# --------------------------------------------------------------------------- settings


def _floats(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise StabilityError(f"{option}: expected comma-separated numbers, got {text!r}") from None
    if not values or any(not math.isfinite(v) or v < 0 for v in values):
        raise StabilityError(f"{option}: expected non-negative numbers, got {text!r}")
    return sorted(set(values))


@dataclass
class StabilitySettings:
    """The suite's budgets, resolved (stability_settings; full or --quick)."""

    quick: bool
    seeds: int
    scene_size: tuple[int, int]
    scene_views: int
    orbit_views: int
    sparse: list[int]              # training-view counts of the sparse cases
    factors: list[float]           # pose displacement factors of the extrapolation study
    teacher: dict[str, int]        # the NeRF teacher's size
    teacher_steps: int
    teacher_batch: int
    student: tuple[int, int, int]  # depth, width, K
    student_samples: int
    steps: int
    batch: int
    real: list[str]                # real captures (--real / DATA)
    factor: int                    # their image downscale factor
    directions: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples as lists), as stability.json and the journal record it."""
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}


@dataclass
class StabilityContext:
    """Where the suite runs and what it loaded: the models folder, threads, the datasets and
    evaluation views of every case."""

    models: Path
    threads: int
    datasets: dict = field(default_factory=dict)   # case name -> (dataset, analytic or None)
    views: dict = field(default_factory=dict)      # case name -> evaluation views


def stability_settings(args) -> StabilitySettings:
    """The suite's budgets (full or --quick), every option checked."""
    q = bool(args.quick)
    s = {
        "quick": q,
        "seeds": args.seeds if args.seeds is not None else (2 if q else 3),
        "scene_size": (24, 18) if q else (64, 48),
        "scene_views": args.scene_views or (12 if q else 30),
        "orbit_views": 9 if q else 30,
        "sparse": [int(v) for v in _floats(args.sparse or ("5" if q else "5,10,20"), "--sparse")],
        "factors": _floats(args.factors or ("0,1,2" if q else "0,1,1.25,1.5,2,3,4,6,8"),
                           "--factors"),
        # Small models: the suite trains 2 students and a teacher per case and seed on a CPU;
        # what it compares is methods of equal size under the same budget, not peak quality.
        "teacher": ({"depth": 2, "width": 32, "n_coarse": 16, "n_fine": 16} if q else
                    {"depth": 4, "width": 64, "n_coarse": 32, "n_fine": 32}),
        "teacher_steps": args.teacher_steps or (30 if q else 400),
        "teacher_batch": 256 if q else 512,
        "student": (2, 32, 4) if q else (4, 128, 8),
        "student_samples": 16 if q else 64,
        "steps": args.steps or (20 if q else 300),
        "batch": args.batch or (256 if q else 512),
        "real": [str(p) for p in ([args.data] if args.data else []) + list(args.real or [])],
        "factor": args.factor or 8,
        "directions": 4,
    }
    if s["seeds"] < 1:
        raise StabilityError(f"--seeds must be >= 1, got {s['seeds']}")
    if any(n < 2 for n in s["sparse"]):
        raise StabilityError(f"--sparse: view counts must be >= 2, got {args.sparse!r}")
    for key in ("teacher_steps", "steps", "batch"):
        if s[key] < 1:
            raise StabilityError(f"--{key.replace('_', '-')} must be >= 1, got {s[key]}")
    for path in s["real"]:
        if not Path(path).is_dir():
            raise StabilityError(f"--real {path}: dataset folder not found")
    if args.scene:
        raise StabilityError("--suite stability builds its own built-in cases; drop --scene "
                             "(real captures go in --real)")
    return StabilitySettings(**s)


def suite_cases(settings: StabilitySettings) -> list[Case]:
    cases = [Case("forward", "builtin:forward", extrapolate=True)]
    cases += [Case(f"sparse-{n}", "builtin:forward", n_train=n) for n in settings.sparse]
    cases.append(Case("orbit", "builtin:orbit"))
    cases += [Case(f"real:{Path(p).name}", p) for p in settings.real]
    return cases


# --------------------------------------------------------------------------- cameras and truth


def _mean_rotation(rots: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of [N, 3, 3] rotations (SVD projection of their sum)."""
    u, _, vt = np.linalg.svd(rots.sum(0))
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def extrapolation_cameras(train_cams: list[Camera], factors: list[float], like: Camera,
                          n_directions: int = 4) -> list[dict[str, Any]]:
    """Cameras at ``factor`` times the spread of the training positions, still aimed at the scene.

    The mean training position moves along the two principal axes of the training positions
    (directions at 360/n_directions degree steps in that plane) by factor times the largest
    extent of the training positions along that direction's axis. Each camera looks at the point
    the training cameras look at (pose_stats.look_at_centre), up along the mean training up, so
    the view keeps the scene in frame and what changes is the viewpoint (a camera translated
    without turning would look past the scene at large factors: easy background, not
    extrapolation); without such a point (parallel optical axes) it keeps the mean training
    rotation. Intrinsics from ``like``. Factor 0 is the mean pose (one camera), 1 the edge of the
    capture, 2 twice as far out.

    Returns:
        [{"factor", "direction" (degrees), "camera"}], in factor order.
    """
    from nerdf.runtime.pose_stats import look_at_centre
    from nerdf.runtime.cameras import look_at

    c2ws = np.stack([c.c2w for c in train_cams])
    pos = c2ws[:, :3, 3]
    mu = pos.mean(0)
    _, _, vt = np.linalg.svd(pos - mu, full_matrices=False)
    axes = vt[:2]
    extent = np.abs((pos - mu) @ axes.T).max(0)                         # [2]
    rot = _mean_rotation(c2ws[:, :3, :3])
    try:
        target = look_at_centre(c2ws)
    except ValueError:
        target = None
    out = []
    for f in factors:
        angles = [0.0] if f == 0 else [360.0 * k / n_directions for k in range(n_directions)]
        for deg in angles:
            a = math.radians(deg)
            eye = mu + f * (math.cos(a) * extent[0] * axes[0] + math.sin(a) * extent[1] * axes[1])
            if target is not None:
                c2w = look_at(eye, target, rot[:, 1])
            else:
                c2w = np.eye(4)
                c2w[:3, :3], c2w[:3, 3] = rot, eye
            cam = Camera(c2w, like.fx, like.fy, like.cx, like.cy, like.width, like.height,
                         f"x{f:g}_{deg:.0f}")
            out.append({"factor": float(f), "direction": deg, "camera": cam})
    return out


def exact_views(analytic, cams: list[Camera], n_samples: int = 1024) -> list[dict[str, np.ndarray]]:
    """Ground truth of a built-in scene at any camera of the loaded frame: the analytic field of
    ``analytic`` (train/teachers.py: AnalyticTeacher) rendered exactly as the dataset's images were
    (train/scene_field.py: render_field over the rig's [near, far] in the file frame), plus the
    region masks of each view.

    Returns:
        per camera {"rgb" [H, W, 3], "masks": {region: bool [H, W]}}.
    """
    import torch

    from nerdf.train import scene_field, scene_rigs, scenes

    field, scale = analytic.field, analytic.file_scale
    near, far = scene_rigs.RIG_BOUNDS[field.kind]
    out = []
    for cam in cams:
        o, d = camera_rays(cam)
        o_file, d_file = analytic.rays_to_file(torch.from_numpy(o), torch.from_numpy(d))
        # camera_rays gives t = z-depth in the loaded frame, scale times the file frame's, so the
        # rig's file-frame bounds are scale times larger in t
        res = scene_field.render_field(field, o_file, d_file, near * scale, far * scale,
                                       n_samples, field.background, parts=True)
        h, w = cam.height, cam.width
        depth = res["depth"].numpy().reshape(h, w) / scale
        masks = scenes.region_masks(res["parts"].numpy().reshape(h, w, -1), depth)
        out.append({"rgb": res["rgb"].numpy().reshape(h, w, 3), "masks": masks})
    return out


# --------------------------------------------------------------------------- scoring


def score_view(rgb: np.ndarray, gt: np.ndarray, masks: dict | None) -> dict[str, Any]:
    """PSNR (whole image and inside each non-empty region mask) of one render; a render with
    NaN/Inf is scored as non-finite (no PSNR), which the report counts."""
    from nerdf.runtime.metrics import psnr
    from nerdf.train.evaluation import ssim

    finite = bool(np.all(np.isfinite(rgb)))
    row: dict[str, Any] = {"finite": finite}
    if not finite:
        return row
    row["psnr"], row["ssim"] = psnr(rgb, gt), ssim(rgb, gt)
    if masks:
        row["regions"] = {k: psnr(rgb, gt, masks[k]) for k in REGIONS
                          if k in masks and int(masks[k].sum()) >= 4}
    return row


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
    from nerdf.train.teacher_training import TeacherTrainingError, train_teacher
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
    training: dict[str, Any] = {}
    t0 = time.monotonic()
    try:
        metrics = train_teacher(dataset, "nerf", folder / "teacher.pt",
                                steps=settings.teacher_steps, batch_rays=settings.teacher_batch,
                                seed=seed, log=lambda m: None, config=dict(settings.teacher),
                                eval_every=settings.teacher_steps, eval_views=1, eval_stride=4,
                                final_eval_stride=4, checkpoint_every_s=600.0)
    except TeacherTrainingError as err:          # raised on a non-finite loss, among others
        training["teacher"] = {"status": f"failed: {err}", "finite": False}
        return training, None, {}
    # finished = the loss was finite at every step (a non-finite one raises above)
    training["teacher"] = {"status": "ok", "finite": True, "steps": metrics["steps"],
                           "seconds": round(time.monotonic() - t0, 1)}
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


def evaluation_views(case: Case, dataset, analytic, settings: StabilitySettings) -> dict[str, list[dict]]:
    """What every method of a case is scored on, the same for every seed: {"test": held-out views
    (with region masks on built-in cases), "extrapolation": extrapolated cameras with exact ground
    truth (cases that extrapolate)}; each view {"camera", "rgb", "pose_risk", ["masks"],
    ["factor", "direction"]}."""
    from nerdf.runtime.pose_stats import pose_risk

    train_cams, _ = dataset.subset("train")
    test_cams, test_images = dataset.subset("test")
    views = {"test": [{"camera": c, "rgb": img} for c, img in zip(test_cams, test_images)]}
    if analytic is not None:
        for v, ex in zip(views["test"], exact_views(analytic, test_cams)):
            v["masks"] = ex["masks"]
    if case.extrapolate:
        extra = extrapolation_cameras(train_cams, settings.factors, test_cams[0],
                                      settings.directions)
        for v, ex in zip(extra, exact_views(analytic, [e["camera"] for e in extra])):
            v.update(rgb=ex["rgb"], masks=ex["masks"])
        views["extrapolation"] = extra
    dist = dataset.scene.pose_distribution
    for v in (v for group in views.values() for v in group):
        v["pose_risk"] = float(pose_risk(dist, v["camera"].c2w))
    return views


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


# --------------------------------------------------------------------------- aggregation


def _mean_std(values: list[float]) -> dict[str, Any]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)}


def _view_mean(rows: list[dict], key: str, region: str | None = None) -> float | None:
    vals = [(r.get("regions", {}).get(region) if region else r.get(key)) for r in rows]
    vals = [x for x in vals if x is not None and math.isfinite(x)]
    return float(np.mean(vals)) if vals else None


def summarise(runs: list[dict], factors: list[float]) -> dict[str, Any]:
    """Per case and method: mean/std over seeds of held-out PSNR, SSIM, region PSNRs and the
    extrapolation curve (PSNR, drop against factor 0, mean pose_risk per factor)."""
    out: dict[str, Any] = {}
    for case in dict.fromkeys(r["case"] for r in runs):
        mine = [r for r in runs if r["case"] == case]
        methods = [m for m in METHOD_ORDER if any(m in r["eval"] for r in mine)]
        summary: dict[str, Any] = {"seeds": len(mine), "n_train": mine[0]["n_train"], "methods": {}}
        for m in methods:
            evs = [r["eval"][m] for r in mine if m in r["eval"]]
            test = [e["test"] for e in evs]
            entry: dict[str, Any] = {
                "psnr": _mean_std([_view_mean(t, "psnr") for t in test]),
                "ssim": _mean_std([_view_mean(t, "ssim") for t in test]),
                "regions": {g: _mean_std([_view_mean(t, "", g) for t in test]) for g in REGIONS
                            if any(_view_mean(t, "", g) is not None for t in test)},
                "non_finite_views": sum(not row["finite"] for e in evs for rows in e.values()
                                        for row in rows),
            }
            if all("extrapolation" in e for e in evs) and evs:
                curve = []
                for f in factors:
                    per_seed = [[row for row in e["extrapolation"] if row["factor"] == f]
                                for e in evs]
                    base = [[row for row in e["extrapolation"] if row["factor"] == factors[0]]
                            for e in evs]
                    drops = [(_view_mean(b, "psnr") - _view_mean(p, "psnr"))
                             if _view_mean(b, "psnr") is not None
                             and _view_mean(p, "psnr") is not None else None
                             for b, p in zip(base, per_seed)]
                    curve.append({"factor": f,
                                  "psnr": _mean_std([_view_mean(p, "psnr") for p in per_seed]),
                                  "drop_db": _mean_std(drops),
                                  "pose_risk": _mean_std([_view_mean(p, "pose_risk")
                                                          for p in per_seed])})
                entry["extrapolation"] = curve
            summary["methods"][m] = entry
        out[case] = summary
    return out


def risk_at_drop(curve: list[dict], drop_db: float = FAIL_DB) -> dict[str, Any]:
    """The pose_risk at which the mean PSNR drop first reaches drop_db, by linear interpolation
    between neighbouring factors of an extrapolation curve; None (with the largest drop seen)
    when it never does."""
    pts = [(c["pose_risk"]["mean"], c["drop_db"]["mean"], c["factor"]) for c in curve
           if c["pose_risk"]["mean"] is not None and c["drop_db"]["mean"] is not None]
    for (r0, d0, f0), (r1, d1, f1) in zip(pts, pts[1:]):
        if d0 < drop_db <= d1:
            w = (drop_db - d0) / (d1 - d0)
            return {"pose_risk": r0 + w * (r1 - r0), "factor": f0 + w * (f1 - f0)}
    if pts and pts[0][1] >= drop_db:
        return {"pose_risk": pts[0][0], "factor": pts[0][2]}
    return {"pose_risk": None, "factor": None,
            "max_drop_db": max((p[1] for p in pts), default=None),
            "at_risk": pts[-1][0] if pts else None}


def training_stability(runs: list[dict]) -> dict[str, Any]:
    """Seed study: how many training runs of each kind finished with a finite loss."""
    out: dict[str, Any] = {}
    for r in runs:
        for kind, t in r["training"].items():
            e = out.setdefault(kind, {"runs": 0, "finite": 0, "failed": []})
            e["runs"] += 1
            if t.get("status") == "ok" and t.get("finite"):
                e["finite"] += 1
            else:
                e["failed"].append(f"{r['case']} seed {r['seed']}: {t.get('status')}")
    return out


def failures(summary: dict, calibration: dict) -> list[str]:
    """Plain sentences: where each method loses FAIL_DB or more (against its own forward-scene
    figure, inside the hard regions, with extrapolation) or, for a student, TEACHER_GAP_DB against
    the teacher it was distilled from, and by how much."""
    lines = []
    base = summary.get("forward", {}).get("methods", {})
    for m in METHOD_ORDER:
        if m not in base or base[m]["psnr"]["mean"] is None:
            continue
        ref = base[m]["psnr"]["mean"]
        found = []
        for case, s in summary.items():
            e = s["methods"].get(m)
            if case == "forward" or not e or e["psnr"]["mean"] is None:
                continue
            drop = ref - e["psnr"]["mean"]
            if drop >= FAIL_DB:
                found.append(f"{case} ({e['psnr']['mean']:.2f} dB, -{drop:.1f} dB against forward)")
        for g, v in base[m]["regions"].items():
            if v["mean"] is not None and ref - v["mean"] >= FAIL_DB:
                found.append(f"{g} regions ({v['mean']:.2f} dB, -{ref - v['mean']:.1f} dB "
                             "against its whole image)")
        cal = calibration.get(m, {})
        if cal.get("factor") is not None:
            found.append(f"extrapolation beyond {cal['factor']:.2f}x the training spread "
                         f"(pose_risk {cal['pose_risk']:.2f}: -{FAIL_DB:g} dB against the mean pose)")
        if m != "teacher":
            for case, s in summary.items():
                e, t = s["methods"].get(m), s["methods"].get("teacher")
                if e and t and e["psnr"]["mean"] is not None and t["psnr"]["mean"] is not None \
                        and t["psnr"]["mean"] - e["psnr"]["mean"] >= TEACHER_GAP_DB:
                    found.append(f"distilling {case} ({t['psnr']['mean'] - e['psnr']['mean']:.1f}"
                                 " dB below its teacher)")
        n_bad = sum(s["methods"].get(m, {}).get("non_finite_views", 0) for s in summary.values())
        if n_bad:
            found.append(f"{n_bad} renders with NaN/Inf")
        lines.append(f"- **{m}** (forward {ref:.2f} dB) fails at: " +
                     ("; ".join(found) if found else f"nothing measured here loses {FAIL_DB:g} dB"))
    return lines


# --------------------------------------------------------------------------- report


def _ms(v: dict | None, spec: str = ".2f") -> str:
    if not v or v.get("mean") is None:
        return "-"
    return f"{v['mean']:{spec}} ± {v['std']:{spec}}" if v["n"] > 1 else f"{v['mean']:{spec}}"


def write_markdown(path: Path, result: dict) -> None:
    s = result["summary"]
    st, t = result["settings"], result["settings"]["teacher"]
    lines = ["# nerdf-bench --suite stability", "", f"`{result['command']}`", "",
             f"Each figure: mean ± std over {st['seeds']} seeds (PSNR dB on held-out views unless "
             f"said). Teacher: NeRF {t['depth']}x{t['width']}, {t['n_coarse']}+{t['n_fine']} "
             f"samples, {st['teacher_steps']} steps of {st['teacher_batch']} rays; students "
             f"D{st['student'][0]} W{st['student'][1]} (NeRDF K {st['student'][2]}), "
             f"{st['steps']} distillation steps of {st['batch']} rays; \"(exact teacher)\": "
             f"distilled from the analytic field instead; {result['seconds']:.0f} s in this "
             "invocation (runs kept by --resume not counted).", "",
             "## Where each method fails", "", *result["failures"], "",
             "## Cases", "", "| case | train views | " + " | ".join(METHOD_ORDER) + " |",
             "|---|---|" + "---|" * len(METHOD_ORDER)]
    for case, e in s.items():
        lines.append(f"| {case} | {e['n_train']} | " + " | ".join(
            _ms(e["methods"].get(m, {}).get("psnr")) for m in METHOD_ORDER) + " |")
    lines += ["", "## Regions (built-in forward scene, PSNR inside each mask)", "",
              "| method | whole | " + " | ".join(REGIONS) + " |", "|---|---|" + "---|" * len(REGIONS)]
    for m, e in s.get("forward", {}).get("methods", {}).items():
        lines.append(f"| {m} | {_ms(e['psnr'])} | " +
                     " | ".join(_ms(e["regions"].get(g)) for g in REGIONS) + " |")
    fwd = s.get("forward", {}).get("methods", {})
    if any("extrapolation" in e for e in fwd.values()):
        factors = [c["factor"] for c in next(e for e in fwd.values() if "extrapolation" in e)
                   ["extrapolation"]]
        lines += ["", "## View extrapolation (forward scene, ground truth exact)", "",
                  "PSNR at cameras moved to each multiple of the training pose spread "
                  "(pose_risk: the runtime's score of those cameras).", "",
                  "| method | " + " | ".join(f"{f:g}x" for f in factors) + " |",
                  "|---|" + "---|" * len(factors)]
        risk_row = next(e for e in fwd.values() if "extrapolation" in e)["extrapolation"]
        lines.append("| pose_risk | " + " | ".join(_ms(c["pose_risk"]) for c in risk_row) + " |")
        for m, e in fwd.items():
            if "extrapolation" in e:
                lines.append(f"| {m} | " + " | ".join(_ms(c["psnr"]) for c in e["extrapolation"])
                             + " |")
        lines += ["", "Pose-risk calibration (PSNR drop of 3 dB against the mean pose):", ""]
        for m, c in result["calibration"].items():
            lines.append(f"- {m}: " + (f"pose_risk {c['pose_risk']:.2f} ({c['factor']:.2f}x the "
                                       "spread)" if c.get("pose_risk") is not None else
                                       f"not reached (largest drop {_fmt(c.get('max_drop_db'))} dB "
                                       f"at pose_risk {_fmt(c.get('at_risk'))})"))
    lines += ["", "## Precision", ""]
    for case, e in s.items():
        for st in STUDENTS:
            a, b = e["methods"].get(st, {}).get("psnr"), e["methods"].get(f"{st} int8", {}).get("psnr")
            if a and b and a["mean"] is not None and b["mean"] is not None:
                lines.append(f"- {case}: {st} int8 - fp32 = {b['mean'] - a['mean']:+.3f} dB")
    lines.append(f"- fp16 on a GPU provider: {result['gpu_fp16']}")
    lines += ["", "## Training stability (seed study)", ""]
    for kind, t in result["training_stability"].items():
        lines.append(f"- {kind}: {t['finite']}/{t['runs']} runs finished with a finite loss"
                     + (f"; failed: {'; '.join(t['failed'])}" if t["failed"] else ""))
    lines.append(f"- renders with NaN/Inf: {result['non_finite_views']}")
    lines += ["", "Charts: extrapolation.png, sparse.png, regions.png.", ""]
    write_text_atomic(path, "\n".join(lines))


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def write_charts(out: Path, result: dict) -> list[str]:
    """extrapolation.png, sparse.png, regions.png (those with data). Returns the names written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, written = result["summary"], []

    def save(fig, name):
        atomic_write(out / name, lambda tmp: fig.savefig(tmp, format="png", dpi=110,
                                                         bbox_inches="tight"), suffix=".png")
        plt.close(fig)
        written.append(name)

    fwd = s.get("forward", {}).get("methods", {})
    if any("extrapolation" in e for e in fwd.values()):
        fig, ax = plt.subplots(figsize=(6, 4))
        for m, e in fwd.items():
            if "extrapolation" not in e:
                continue
            c = [p for p in e["extrapolation"] if p["psnr"]["mean"] is not None]
            ax.errorbar([p["factor"] for p in c], [p["psnr"]["mean"] for p in c],
                        yerr=[p["psnr"]["std"] for p in c], marker="o", capsize=3, label=m)
        ax.set_xlabel("camera offset / training pose spread")
        ax.set_ylabel("PSNR (dB)")
        ax.set_title("View extrapolation (built-in forward scene)")
        ax.grid(alpha=0.3)
        ax.legend()
        save(fig, "extrapolation.png")
    sparse = sorted(((e["n_train"], c) for c, e in s.items()
                     if c.startswith("sparse-") or c == "forward"), key=lambda t: t[0])
    if len(sparse) > 1:
        fig, ax = plt.subplots(figsize=(6, 4))
        for m in METHOD_ORDER:
            pts = [(n, s[c]["methods"][m]["psnr"]) for n, c in sparse
                   if m in s[c]["methods"] and s[c]["methods"][m]["psnr"]["mean"] is not None]
            if pts:
                ax.errorbar([p[0] for p in pts], [p[1]["mean"] for p in pts],
                            yerr=[p[1]["std"] for p in pts], marker="o", capsize=3, label=m)
        ax.set_xscale("log")
        ax.set_xlabel("training views")
        ax.set_ylabel("held-out PSNR (dB)")
        ax.set_title("Sparse training views (teacher, then students)")
        ax.grid(alpha=0.3)
        ax.legend()
        save(fig, "sparse.png")
    if fwd and any(e["regions"] for e in fwd.values()):
        fig, ax = plt.subplots(figsize=(7, 4))
        groups = ["whole", *REGIONS]
        names = list(fwd)
        width = 0.8 / max(len(names), 1)
        for i, m in enumerate(names):
            vals = [fwd[m]["psnr"]] + [fwd[m]["regions"].get(g) for g in REGIONS]
            ax.bar([j + i * width for j in range(len(groups))],
                   [v["mean"] if v and v["mean"] is not None else 0.0 for v in vals], width,
                   yerr=[v["std"] if v and v["std"] is not None else 0.0 for v in vals],
                   label=m, capsize=2)
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(groups))], groups)
        ax.set_ylabel("PSNR (dB)")
        ax.set_title("Inside the hard regions (built-in forward scene)")
        ax.legend(fontsize=8)
        save(fig, "regions.png")
    return written


# --------------------------------------------------------------------------- the run


def run_stability(args, log: Callable[[str], None]) -> int:
    import onnxruntime as ort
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
    # Each finished (case, seed) is appended to runs.jsonl at once, so a killed suite loses at
    # most the run in progress: --resume keeps the finished ones (same settings only).
    journal = out / "runs.jsonl"
    done = _read_journal(journal, settings) if args.resume else {}
    if not args.resume:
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
        psnrs = ", ".join(f"{m} {_fmt(_view_mean(e['test'], 'psnr'))}"
                          for m, e in record["eval"].items())
        log(f"   {psnrs} dB ({time.monotonic() - t0:.0f} s)")
    summary = summarise(runs, settings.factors)
    calibration = {m: risk_at_drop(e["extrapolation"])
                   for m, e in summary.get("forward", {}).get("methods", {}).items()
                   if "extrapolation" in e}
    gpu = [p for p in ("CUDAExecutionProvider", "TensorrtExecutionProvider")
           if p in ort.get_available_providers()]
    result = {
        "version": 1, "suite": "stability",
        "command": " ".join(["nerdf-bench", *(sys.argv[1:] if args.argv is None else args.argv)]),
        "settings": settings.to_dict(),
        "threads": threads, "cases": [dataclasses.asdict(c) for c in cases],
        "runs": runs, "summary": summary, "calibration": calibration,
        "training_stability": training_stability(runs),
        "non_finite_views": sum(e["methods"][m]["non_finite_views"] for e in summary.values()
                                for m in e["methods"]),
        "gpu_fp16": ("not measured: a GPU provider is present but fp16 export is not built "
                     f"({', '.join(gpu)})" if gpu else
                     "not measured: this onnxruntime has no GPU provider"),
    }
    result["failures"] = failures(summary, calibration)
    result["seconds"] = round(time.monotonic() - start, 1)
    write_text_atomic(out / "stability.json", json.dumps(result, indent=2, default=json_default))
    write_markdown(out / "stability.md", result)
    result["charts"] = write_charts(out, result)
    log(f"wrote {out / 'stability.json'}, stability.md, {', '.join(result['charts'])} "
        f"in {result['seconds']:.0f} s")
    for line in result["failures"]:
        print(line.replace("**", ""))
    for m, c in calibration.items():
        print(f"pose_risk at -{FAIL_DB:g} dB, {m}: {_fmt(c.get('pose_risk'))}")
    return 0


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
