"""``nerdf-pipeline [DATA]``: photos to a deployed model in one command.

    posed dataset (DATA), or poses recovered from a folder of plain photos (nerdf-data sfm), or
    the built-in forward-facing scene (no DATA) -> train a teacher from the images -> distil
    NeRDF from that teacher -> export ONNX (parity-checked) -> render the held-out views and a
    camera path through onnxruntime (PNG frames and an H.264 mp4) -> summary.json

Each stage is the same code the individual commands run; this module only chains them and times
them. Budgets default to a run of about 10-15 minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from nerdf.runtime.cli_common import (
    add_debug,
    add_output,
    add_renamed,
    add_threads,
    add_version,
    parse_wxh,
    run_command,
)
from nerdf.runtime.cpu import physical_cores
from nerdf.runtime.files import write_text_atomic
from nerdf.train.cli_options import (
    add_loading_options,
    add_photo_phase_options,
    add_sfm_options,
    check_photo_phase_options,
    distortion_policy,
)

# Held-out views rendered and scored through onnxruntime by default (Blender's lego has 200).
DEFAULT_TEST_VIEWS = 25


# A grid sized to the 128x96 built-in views (the grid teacher's NDC defaults are sized for
# 504x378 captures such as horns); measured: 22.6 dB after 2 minutes on a loaded machine.
TEACHER_GRID = {"res_init": [48, 48, 24], "res_final": [128, 128, 64]}
# The width NDC_SHORT_BUDGET_GRID is sized for (LLFF at factor 8).
NDC_REFERENCE_WIDTH = 504
# The main job's forward-facing teacher at that width: its minutes are few, so its grid stops
# at 448 x 448, not at the grid teacher's own default (576, sized for 30 CPU-minutes). Horns,
# the default 4 minutes, 1 thread, side by side: 448 21.78 dB (757 steps), 576 21.15 (681); the
# shipped planes student 19.67 and 19.65 dB (BENCHMARKS.md issue 21).
NDC_SHORT_BUDGET_GRID = {"res_init": [128, 128, 64], "res_final": [448, 448, 224]}


def _log(msg: str) -> None:
    print(f"[nerdf-pipeline] {msg}", file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nerdf-pipeline", description=__doc__.splitlines()[0])
    add_version(p)
    p.add_argument("data", nargs="?", type=Path, default=None,
                   help="a posed dataset (LLFF, Blender, nerfstudio / instant-ngp, IDR / NeuS "
                        "folder) or a folder of plain photos (poses by structure from motion, "
                        "nerdf-data sfm); default: the built-in forward-facing scene")
    add_output(p, "output folder (default runs/demo; --out is the older spelling)",
               default=Path("runs/demo"), dest="out", aliases=("--out",))
    add_loading_options(p)
    add_sfm_options(p)  # for a folder of photos without poses
    p.add_argument("--test-views", type=int, default=DEFAULT_TEST_VIEWS,
                   help=f"held-out views scored, evenly spaced (default {DEFAULT_TEST_VIEWS})")
    p.add_argument("--views", type=int, default=30, help="built-in scene: views (default 30)")
    p.add_argument("--scene-size", default="128x96",
                   help="built-in scene: views' WxH (default 128x96)")
    add_renamed(p, "--size", "--scene-size")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--teacher-minutes", type=float, default=4.0,
                   help="teacher budget, wall-clock minutes (default 4)")
    p.add_argument("--student-minutes", type=float, default=6.0,
                   help="student budget, wall-clock minutes (default 6)")
    # D2 W128: on the built-in scene at equal time 32.58 dB against D4 W256's 32.46, at 1.9-2.2x
    # the frame rate (BENCHMARKS.md, issue 24): with planes features the MLP only has to
    # integrate them, and a wider one is time spent per pixel for nothing.
    p.add_argument("--depth", type=int, default=2, help="student depth (default 2; paper 8)")
    p.add_argument("--width", type=int, default=128, help="student width (default 128; paper 384)")
    p.add_argument("--K", dest="n_fourier", type=int, default=12,
                   help="Fourier terms per ray (default 12)")
    p.add_argument("--grid", choices=["planes", "vm", "none"], default="planes",
                   help="planes: learned tri-plane features at 8 path points (the default; "
                        "with the photos at the end it lands above its teacher: +1.9 dB on an AVX2 "
                        "CPU, 26 FPS at 128x96 on 2 threads); vm: the grid teacher's own tables "
                        "copied (surface features, frozen; train/teacher_features.py; 0.59 dB under "
                        "its teacher, and slow: 0.76 FPS at 128x96 on 1 thread before the density "
                        "lattice, BENCHMARKS.md issue 21); none: the paper's encoding (16 points)")
    p.add_argument("--vm-colour", choices=["surface", "slabs"], default="surface",
                   help="--grid vm on a forward-facing scene: surface (default): the teacher's "
                        "appearance read where the light comes from; slabs: each slab's colour "
                        "baked as the reference view sees it (nerdf-train student --vm-colour "
                        "slabs), whose frame models shade every pixel with --shading-slabs slabs")
    p.add_argument("--shading-slabs", type=int, default=None, metavar="K",
                   help="--vm-colour slabs: the frame models' pixels composite the K slabs of "
                        "largest weight of their block at their own ray (default 8; 0: plain "
                        "frame models; nerdf-train upsampler --shading-slabs)")
    # One level, half the lookups of two (BENCHMARKS.md, issue 24). 256^2, not 128^2: with the
    # photos at the end (--finetune) the student learns detail its teacher's 128^3 grid does not
    # hold: 37.33 dB against 34.25 at 128^2 beside a 35.73 dB teacher, at 0.95x the frame rate
    # (BENCHMARKS.md, issue 21).
    p.add_argument("--grid-res", type=int, default=256,
                   help="planes: coarsest plane resolution (default 256)")
    p.add_argument("--grid-levels", type=int, default=1,
                   help="planes: levels, each twice the resolution of the last (default 1)")
    # 32 bins along the ray for the Fourier rendering (nerdf-train's default is 64): on the
    # built-in scene at equal time 32.62 dB against 32.69, at 1.14x the frame rate (BENCHMARKS.md,
    # issue 24); 32 still resolves the K = 12 series (2K = 24 coefficients a channel).
    p.add_argument("--samples", type=int, default=32,
                   help="bins along the ray the Fourier series is rendered at (default 32)")
    p.add_argument("--path-frames", type=int, default=30,
                   help="frames of the camera path video (default 30)")
    # 16 (not 4) and a final 35% on the photos: the student stage against one 35.73 dB teacher,
    # 6 minutes, 1 thread: 33.13 dB as before, 34.15 with the photos, 34.25 with both
    # (BENCHMARKS.md, issue 21, "The main job's gap to its teacher").
    p.add_argument("--bank-max-uses", type=int, default=16,
                   help="the ray bank hands each teacher ray to the student at most this often "
                        "(default 16)")
    p.add_argument("--lr", type=float, default=5e-4, help="student learning rate")
    add_photo_phase_options(p, default_fraction=0.35)
    p.add_argument("--mining", type=float, default=0.0,
                   help="fraction of each batch drawn by the student's error (hard-ray mining)")
    p.add_argument("--target-fps", type=float, default=10.0,
                   help="ship the most accurate of the full-resolution student and its frame "
                        "models (--frame-factors) that renders this many frames a second at "
                        "--target-size on this CPU; the fastest of those within --max-ship-loss when "
                        "none does (default 10)")
    p.add_argument("--target-size", default="504x378",
                   help="frame WxH the --target-fps is measured at (default 504x378)")
    p.add_argument("--max-ship-loss", type=float, default=1.0,
                   help="never ship a frame model more than this many dB under the "
                        "full-resolution student on the held-out views (default 1.0)")
    p.add_argument("--frame-factors", default="2,4",
                   help="frame-model candidates: one evaluation per f x f pixels for each f "
                        "(default 2,4; none: ship the full-resolution student)")
    p.add_argument("--provider", default="cpu",
                   help="onnxruntime provider for the renders (default cpu)")
    add_threads(p, "torch and onnxruntime threads")
    add_debug(p)
    return p


class _Stages:
    """Wall seconds of each stage, logged as each one ends (summary.json's stages_seconds)."""

    def __init__(self) -> None:
        self.start = time.monotonic()
        self.seconds: dict[str, float] = {}

    def done(self, name: str, t0: float) -> None:
        self.seconds[name] = round(time.monotonic() - t0, 1)
        _log(f"{name} done in {self.seconds[name]} s (total {time.monotonic() - self.start:.0f} s)")


def run(args) -> int:
    """The main job: scene, teacher, student, export, what to ship, renders, summary.json."""
    import torch

    from nerdf.bench.frontier import frame_factors

    # What to ship is checked before minutes of training, not after.
    factors = frame_factors(args.frame_factors, "--frame-factors")
    target_size = parse_wxh(args.target_size, "--target-size")
    if not args.target_fps > 0:
        raise ValueError(f"--target-fps must be > 0, got {args.target_fps}")
    if args.grid_res < 2 or args.grid_levels < 1:
        raise ValueError(f"--grid-res must be >= 2 and --grid-levels >= 1, got {args.grid_res} "
                         f"and {args.grid_levels}")
    if args.samples < 2:
        raise ValueError(f"--samples must be >= 2, got {args.samples}")
    if not args.max_ship_loss >= 0:
        raise ValueError(f"--max-ship-loss must be >= 0, got {args.max_ship_loss}")
    check_photo_phase_options(args)
    if args.bank_max_uses < 1:
        raise ValueError(f"--bank-max-uses must be >= 1, got {args.bank_max_uses}")
    _check_slab_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    stages = _Stages()

    t0 = time.monotonic()
    dataset, source = _load_data(args, out)
    if args.vm_colour == "slabs" and dataset.scene.kind != "ndc":
        raise ValueError("--vm-colour slabs bakes colours on slabs of NDC depth: it needs a "
                         f"forward-facing capture; this one's scene is {dataset.scene.kind!r}")
    stages.done("scene", t0)

    t0 = time.monotonic()
    teacher_config = _teacher_config(dataset, source)
    teacher, teacher_metrics = _train_teacher(args, dataset, teacher_config, out / "teacher.pt")
    stages.done("teacher", t0)

    t0 = time.monotonic()
    student_cfg, student_metrics = _distil(args, teacher, dataset, teacher_metrics,
                                           out / "student.pt")
    stages.done("student", t0)

    t0 = time.monotonic()
    report = _export(dataset, out / "student.pt", out / "scene.onnx")
    stages.done("export", t0)

    t0 = time.monotonic()
    shipping = _ship(args, dataset, out, factors, target_size)
    stages.done("ship", t0)

    t0 = time.monotonic()
    rendered = _render(args, dataset, out)
    stages.done("render", t0)

    summary = {
        "data": source,
        "teacher_grid": teacher_config,
        "teacher_psnr": teacher_metrics["psnr_test"],
        "student_psnr_torch": student_metrics["held_out"]["psnr"],
        "student_psnr_onnx": rendered["psnr"],
        # Both on the same held-out views; negative when the student is worse than its teacher.
        "teacher_psnr_held_out": student_metrics["teacher_held_out_psnr"],
        "student_minus_teacher_db": student_metrics["student_minus_teacher_db"],
        "ray_bank": student_metrics["ray_bank"],
        "student_ssim_torch": student_metrics["held_out"].get("ssim"),
        "student_depth_abs_rel": student_metrics["held_out"].get("depth_abs_rel"),
        "parity_max_abs": report["parity_max_abs"],
        # What scene.onnx is: the choice among the full-resolution student (whose PSNR is
        # student_psnr_torch) and its frame models, with every candidate's PSNR and FPS.
        "shipped": shipping,
        "fps_onnx": rendered["fps"],
        "frame_size": [dataset.width, dataset.height],
        "provider": rendered["provider"],
        "minutes": round((time.monotonic() - stages.start) / 60.0, 2),
        "stages_seconds": stages.seconds,
        "student": student_cfg.to_dict(),
        "student_steps": student_metrics["steps"],
        "outputs": {"teacher": "teacher.pt", "student": "student.pt", "onnx": "scene.onnx",
                    "frames": "frames/", "camera_path": "camera_path.json",
                    **({"video": "camera_path.mp4"} if rendered["video"] else {})},
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    _log(f"student {summary['student_psnr_torch']:.2f} dB vs teacher "
         f"{summary['teacher_psnr_held_out']:.2f} dB on the held-out views: "
         f"student_minus_teacher_db {summary['student_minus_teacher_db']:+.2f}")
    return 0


def _check_slab_options(args) -> None:
    """--vm-colour slabs needs --grid vm; --shading-slabs needs slab colours. Resolves the
    default --shading-slabs (8 for a slab-colour student: its x4 frame model is 0.73 dB under
    a D4 W256 student on horns at 6x the frame rate, BENCHMARKS.md issue 24; else 0)."""
    if args.vm_colour == "slabs" and args.grid != "vm":
        raise ValueError("--vm-colour slabs colours the teacher's own tables: it needs --grid vm")
    if args.shading_slabs is None:
        args.shading_slabs = 8 if args.vm_colour == "slabs" else 0
    elif args.shading_slabs < 0:
        raise ValueError(f"--shading-slabs must be >= 0, got {args.shading_slabs}")
    elif args.shading_slabs and args.vm_colour != "slabs":
        raise ValueError("--shading-slabs shades pixels with baked slab colours: it needs "
                         "--grid vm --vm-colour slabs")


def _train_teacher(args, dataset, teacher_config: dict | None, path: Path):
    """Stage 2: the grid teacher from the images -> (teacher, its metrics)."""
    from nerdf.train.teacher_training import train_teacher
    from nerdf.train.teachers import load_teacher

    _log(f"2/5 training the grid teacher from the images ({args.teacher_minutes} min)")
    metrics = train_teacher(dataset, model_type="grid", out_path=path,
                            minutes=args.teacher_minutes, seed=args.seed, log=_log,
                            config=teacher_config)
    return load_teacher(path), metrics


def _distil(args, teacher, dataset, teacher_metrics: dict, path: Path):
    """Stage 3: NeRDF from the teacher -> (student config, distillation metrics)."""
    from nerdf.train.distill import DistillConfig, HeldOut, distill
    from nerdf.train.student import ENCODING_DEFAULTS, GRID_LR_SCALES, StudentConfig
    from nerdf.train.teacher_features import default_vm_student, reference_view

    _log(f"3/5 distilling NeRDF D={args.depth} W={args.width} K={args.n_fourier} grid={args.grid}"
         f"{' colour=slabs' if args.vm_colour == 'slabs' else ''} "
         f"({args.student_minutes} min)")
    test_cams, test_images = dataset.subset("test")
    train_cams, train_images = dataset.subset("train")
    depths = dataset.depths[dataset.split["test"]] if dataset.depths is not None else None
    cfg = DistillConfig(steps=None, minutes=args.student_minutes, eval_every=0,
                        checkpoint_every=200, seed=args.seed, bank_max_uses=args.bank_max_uses,
                        finetune=args.finetune, finetune_teacher_every=args.finetune_teacher_every,
                        mining=args.mining, lr=args.lr)
    encoding = dict(ENCODING_DEFAULTS[args.grid])
    vm = None
    if args.grid == "vm":   # the teacher's tables at the resolution the images resolve
        slab_view = reference_view(dataset.scene.ndc) if args.vm_colour == "slabs" else None
        vm, encoding["n_points"] = default_vm_student(teacher, dataset.scene.kind, dataset.width,
                                                      dataset.height, slab_view)
    student_cfg = StudentConfig(depth=args.depth, width=args.width, n_fourier=args.n_fourier,
                                grid=args.grid, vm=vm, grid_lr_scale=GRID_LR_SCALES[args.grid],
                                grid_res=args.grid_res, grid_levels=args.grid_levels,
                                n_samples=args.samples, **encoding)
    last = [0.0]

    def progress(step, total, info):
        if time.monotonic() - last[0] > 20:
            last[0] = time.monotonic()
            _log(f"   student step {step}: " + ", ".join(f"{k} {v}" for k, v in info.items()))

    metrics, _ = distill(teacher, train_cams, HeldOut(test_cams, test_images, depths),
                         dataset.scene, student_cfg, cfg, path, progress=progress, log=_log,
                         train_images=train_images,
                         # scored on the same test views at every pixel just above
                         teacher_psnr=teacher_metrics["psnr_test"])
    return student_cfg, metrics


def _export(dataset, student_path: Path, onnx_path: Path) -> dict:
    """Stage 4: the student to one ONNX graph, parity-checked on held-out rays -> the report."""
    from nerdf.export.onnx_export import export_student
    from nerdf.train.distill import HeldOut, load_student

    _log("4/5 exporting to ONNX (parity against torch)")
    student, _ = load_student(student_path)
    return export_student(student, onnx_path, held_out_rays=HeldOut(*dataset.subset("test")))


def _ship(args, dataset, out: Path, factors, target_size) -> dict:
    """The full-resolution student or one of its frame models, whichever the speed/accuracy
    frontier puts first at --target-fps (bench/frontier.py) -> summary.json's "shipped"."""
    from nerdf.bench.frontier import choose_shipped
    from nerdf.train.distill import HeldOut

    shaded = f" (pixels shaded with {args.shading_slabs} slabs)" if args.shading_slabs else ""
    _log(f"   choosing what to ship: the full-resolution student"
         f"{''.join(f', x{f}' for f in factors)}{shaded} at {args.target_fps:g} FPS, "
         f"{target_size[0]}x{target_size[1]}")
    train_cams, _ = dataset.subset("train")
    shipping = choose_shipped(out / "student.pt", out / "scene.onnx", train_cams,
                              HeldOut(*dataset.subset("test")),
                              "forward" if dataset.scene.kind == "ndc" else "orbit", out,
                              args.target_fps, target_size, args.threads, factors,
                              max_loss_db=args.max_ship_loss, seed=args.seed,
                              shading_slabs=args.shading_slabs, log=_log)
    chosen = shipping["candidates"][shipping["shipped"]]
    _log(f"   shipping {shipping['shipped']}: {chosen['psnr']:.2f} dB, {chosen['fps']:.1f} FPS "
         f"({shipping['rule']})")
    return shipping


def _render(args, dataset, out: Path) -> dict:
    """Stage 5: the held-out views and a camera path through onnxruntime (PNG frames and an
    H.264 mp4) -> {"psnr": held-out mean, "fps", "provider", "video": whether one was written}."""
    from nerdf.runtime.camera_paths import capture_path
    from nerdf.runtime.images import write_png
    from nerdf.runtime.metrics import psnr
    from nerdf.runtime.model import NerdfModel
    from nerdf.runtime.poses import write_camera_path
    from nerdf.runtime.video import VideoError, VideoWriter

    _log("5/5 rendering held-out views and a camera path through onnxruntime")
    model = NerdfModel.open(out / "scene.onnx", provider=args.provider, threads=args.threads)
    frames_dir = out / "frames"
    scores, frame_times = [], []

    def render(cam):
        t1 = time.perf_counter()
        res = model.render_camera(cam)
        frame_times.append(time.perf_counter() - t1)
        return res["rgb"]

    for i, (cam, image) in enumerate(zip(*dataset.subset("test"))):
        rgb = render(cam)
        scores.append(psnr(rgb, image))
        write_png(frames_dir / "test" / f"view_{i:03d}.png", rgb)
    train_cams, _ = dataset.subset("train")
    _, path = capture_path(train_cams, dataset.scene.kind, dataset.scene.near, dataset.scene.far,
                           n_frames=args.path_frames)
    path_fps = 30.0
    write_camera_path(out / "camera_path.json", path, fps=path_fps)
    # The path also as an H.264 mp4 at the camera path's fps (PyAV, in the train extra).
    try:
        video = VideoWriter(out / "camera_path.mp4", fps=path_fps)
    except VideoError as err:
        video = None
        _log(f"   no camera_path.mp4: {err}")
    try:
        for i, cam in enumerate(path):
            rgb = render(cam)
            write_png(frames_dir / "path" / f"frame_{i:05d}.png", rgb)
            if video is not None:
                video.write(rgb)
        if video is not None:
            _log(f"   wrote {video.close()} ({video.frames} frames, {path_fps:g} fps)")
    finally:
        if video is not None:
            video.abort()  # a no-op once closed; drops the temp file after an error
    return {"psnr": float(np.mean(scores)), "fps": float(len(frame_times) / sum(frame_times)),
            "provider": model.providers[0] if model.providers else args.provider,
            "video": video is not None}


def _teacher_config(dataset, source: dict) -> dict | None:
    """The grid teacher's resolution for this capture: TEACHER_GRID for the built-in scene; a
    forward-facing capture NDC_SHORT_BUDGET_GRID, scaled with its width where it is narrower
    than NDC_REFERENCE_WIDTH (grid cells finer than its pixels only cost time; never coarser
    than TEACHER_GRID); anything else the defaults (None)."""
    if source["kind"] == "builtin":
        return TEACHER_GRID
    if dataset.scene.kind != "ndc":
        return None
    scale = min(1.0, dataset.width / NDC_REFERENCE_WIDTH)
    return {key: [max(floor, 8 * round(r * scale / 8)) for r, floor in
                  zip(NDC_SHORT_BUDGET_GRID[key], TEACHER_GRID[key])]
            for key in ("res_init", "res_final")}


def _load_data(args, out: Path):
    """(dataset with its pose distribution, what it came from: summary.json's "data")."""

    from nerdf.train import builtin, sfm
    from nerdf.train.dataset_plan import DatasetError
    from nerdf.train.datasets import detect_format
    from nerdf.train.scene_spec import BuiltinOptions, load_scene

    if args.data is None:
        w, h = parse_wxh(args.scene_size, "--scene-size")
        _log(f"1/5 generating the built-in forward scene ({args.views} views, {w}x{h})")
        options = BuiltinOptions(out / "scenes", args.views, w, h, args.seed)
        folder = builtin.builtin_dir(out / "scenes", "forward", args.views, w, h, args.seed)
        return load_scene("builtin:forward", builtin_options=options, log=_log).dataset, {
            "kind": "builtin", "path": str(folder)}
    source = {"kind": "dataset", "path": str(args.data)}
    folder = args.data
    try:
        source["format"] = detect_format(folder)[0]
    except DatasetError:
        if not (folder.is_dir() and sfm.list_photos(folder)):
            raise
        _log(f"1/5 {folder} holds photos without poses: structure from motion "
             f"(nerdf-data sfm {folder} -o {out / 'sfm'})")
        report = sfm.photos_to_dataset(folder, out / "sfm", camera_model=args.camera_model,
                                       threads=args.threads or physical_cores(), seed=args.seed,
                                       focal=args.focal, log=_log)
        source.update(kind="photos", sfm=report)
        folder = out / "sfm"
        source["format"] = detect_format(folder)[0]
    _log(f"1/5 loading {folder} ({source['format']})")
    if args.test_views < 1:
        raise ValueError(f"--test-views must be >= 1, got {args.test_views}")
    dataset = load_scene(folder, factor=args.factor, test_views=args.test_views, log=_log,
                         distortion=distortion_policy(args)).dataset
    if not dataset.split.get("test") or not dataset.split.get("train"):
        raise DatasetError(f"{folder}: needs both training and held-out (test) views, has "
                           f"{ {k: len(v) for k, v in dataset.split.items()} }")
    source.update(width=dataset.width, height=dataset.height, views=len(dataset.cameras),
                  kind_of_scene=dataset.scene.kind)
    return dataset, source


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command("nerdf-pipeline", lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
