"""``nerdf-train``'s options and its training runs: ``teacher DATA -o teacher.pt``, ``student ...
-o student.pt`` and ``upsampler STUDENT -o frame.pt``.

Both teacher and student run under ``torchrun`` too (DistributedDataParallel; gloo on CPU, NCCL
on GPUs). The command's entry point is ``app/cli_train.py``: ``student --size auto`` exports and
times its candidates, which the train wing may not import (docs/architecture.md), so the app
wing hands the size search in as ``choose_size``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

from nerdf.runtime.cli_common import (
    add_debug,
    add_output,
    add_quiet,
    add_threads,
    add_version,
    parse_wxh,
)
from nerdf.train.cli_options import (
    add_loading_options,
    add_photo_phase_options,
    check_photo_phase_options,
    distortion_policy,
)


def _progress_bar(total: int | None, desc: str, enabled: bool):
    """A tqdm bar fed with (step, total, info); a no-op when disabled or not rank 0."""
    if not enabled:
        return lambda step, total_, info: None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="step", dynamic_ncols=True, file=sys.stderr)

    def update(step: int, total_, info: dict) -> None:
        bar.n = step
        bar.set_postfix(info, refresh=False)
        bar.refresh()

    return update, bar.close


def _add_run_options(p: argparse.ArgumentParser) -> None:
    """Seed, threads and output verbosity: every subcommand's."""
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    add_threads(p, "torch intra-op threads")
    add_quiet(p, "no progress bar")
    add_debug(p)


def _add_scene_options(p: argparse.ArgumentParser) -> None:
    """How the data is read: built-in scene generation, loading, held-out views."""
    p.add_argument("--cache", type=Path, default=None,
                   help="where built-in scenes are generated (default $NERDF_CACHE or "
                        "~/.cache/nerdf/scenes)")
    p.add_argument("--scene-views", type=int, default=30, help="built-in scene views (default 30)")
    p.add_argument("--scene-size", default="128x96", help="built-in scene WxH")
    add_loading_options(p)
    p.add_argument("--test-views", type=int, default=None,
                   help="score on this many held-out views, evenly spaced over the test split "
                        "(default: all; Blender's lego has 200)")


def _add_common(p: argparse.ArgumentParser) -> None:
    add_output(p, "checkpoint to write (atomically)", required=True)
    p.add_argument("--steps", type=int, default=None, help="step budget")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    p.add_argument("--resume", action="store_true", help="continue from --output if it exists")
    _add_run_options(p)
    _add_scene_options(p)


def build_parser() -> argparse.ArgumentParser:
    """The ``nerdf-train`` parser: the teacher, student and upsampler subcommands."""
    parser = argparse.ArgumentParser(prog="nerdf-train", description=__doc__.splitlines()[0])
    add_version(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_teacher_parser(sub)
    _add_student_parser(sub)
    _add_upsampler_parser(sub)
    return parser


def _add_teacher_parser(sub) -> None:
    """Adds ``teacher``: the model, its optimiser and budget options."""
    t = sub.add_parser("teacher", help="train a teacher radiance field from posed images")
    t.add_argument("data", help="dataset folder (LLFF / Blender / nerfstudio) or builtin:forward|orbit")
    t.add_argument("--model", choices=["grid", "nerf"], default="grid",
                   help="grid: factorised grid (fast on CPU); nerf: vanilla NeRF MLP")
    t.add_argument("--batch", type=int, default=None, help="rays per step")
    t.add_argument("--lr", type=float, default=None,
                   help="learning rate (default: the teacher model's own)")
    t.add_argument("--eval-every", type=int, default=None,
                   help="steps between held-out evaluations (default: the model's own)")
    t.add_argument("--tv", type=float, default=None,
                   help="grid teacher: weight of the total-variation prior on the density and "
                        "appearance planes (default 0.03, teacher_training.GRID_TRAIN_DEFAULTS; "
                        "TensoRF's LLFF setting is 1.0)")
    t.add_argument("--distortion", type=float, default=None,
                   help="grid teacher: weight of the weight-distortion prior (default 0.001)")
    t.add_argument("--upsample-at", default=None, metavar="F,F,...",
                   help="grid teacher: fractions of the run at which the grid is upsampled, "
                        "increasing, in (0, 1) (default 0.04,0.08,0.13,0.2)")
    t.add_argument("--res-final", default=None, metavar="X,Y,Z",
                   help="grid teacher: the grid's resolution after its last upsampling (default "
                        "per scene kind, grid_teacher.SCENE_DEFAULTS: 576,576,224 forward-facing, "
                        "256,256,256 bounded)")
    t.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                   help="what --minutes counts: wall time, or this process's CPU time (fair "
                        "budgets on a shared machine)")
    _add_common(t)


def _add_student_parser(sub) -> None:
    """Adds ``student``: the source, then the option groups of the model, training, bank and size."""
    s = sub.add_parser("student", help="distil a NeRDF (or NeLF) student from a teacher")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--teacher", help="teacher checkpoint (nerdf-train teacher)")
    src.add_argument("--scene", help="builtin:forward or builtin:orbit (exact analytic teacher)")
    _add_student_model_options(s)
    _add_feature_grid_options(s)
    _add_student_training_options(s)
    _add_ray_bank_options(s)
    # the removed flag, still parsed so that _check_bank_flags can name its replacement
    s.add_argument("--teacher-cache", type=int, default=None, help=argparse.SUPPRESS)
    _add_size_search_options(s)
    _add_common(s)


def _add_student_model_options(s: argparse.ArgumentParser) -> None:
    """Adds the student's data, head, MLP and ray-encoding options."""
    s.add_argument("--data", help="dataset the teacher was trained on (held-out views, poses)")
    s.add_argument("--head", choices=["fourier", "rgb"], default="fourier",
                   help="fourier: NeRDF; rgb: NeLF baseline with identical encoding and MLP")
    s.add_argument("--depth", type=int, default=8, help="MLP layers (default 8, the paper)")
    s.add_argument("--width", type=int, default=384, help="MLP width (default 384, the paper)")
    s.add_argument("--K", dest="n_fourier", type=int, default=12, help="Fourier frequencies")
    s.add_argument("--points", dest="n_points", type=int, default=None,
                   help="path points per ray (default: with --grid vm 48 segments of the "
                        "integrated density on forward-facing captures, else 128 point "
                        "samples; 8 with --grid planes, 16 without, as the paper)")
    s.add_argument("--samples", dest="n_samples", type=int, default=64,
                   help="quadrature samples per ray of the Fourier rendering (default 64)")
    s.add_argument("--pe-freqs", type=int, default=10,
                   help="positional-encoding frequencies (default 10)")
    s.add_argument("--sh-degrees", type=int, default=8,
                   help="spherical-harmonic degrees of the ray direction (default 8)")
    s.add_argument("--density", choices=["softplus", "relu"], default="softplus",
                   help="activation of the decoded density (default softplus)")
    s.add_argument("--encoding", default=None,
                   help="encoded ray components, a subset of origin,direction,points (default: "
                        "origin,direction with --grid planes, whose features replace the "
                        "points' encoding; all three without)")


def _add_feature_grid_options(s: argparse.ArgumentParser) -> None:
    """Adds the feature-grid group (--grid, --vm-*, --grid-*)."""
    grid = s.add_argument_group("feature grid (learned planes at the path points, "
                                "train/feature_grid.py)")
    grid.add_argument("--grid", choices=["auto", "none", "planes", "vm"], default="auto",
                      help="auto (default): vm with a grid teacher, planes otherwise; vm: the "
                           "grid teacher's own factorised field copied into the student and "
                           "used as the features (train/teacher_features.py; on horns 25.90 dB "
                           "in 8 min, 0.13 under the teacher, against the planes' 20.25 in 15, "
                           "BENCHMARKS.md issue 21); "
                           "planes: multi-resolution "
                           "tri-plane features of the N path points learned from scratch (+4.6 "
                           "dB over the paper's encoding on the main job); none: the paper's "
                           "encoding only")
    grid.add_argument("--vm-features", choices=["surface", "points", "composited"],
                      default="surface",
                      help="--grid vm: what the MLP sees. surface (default): density at each "
                           "path point, the appearance at the points of largest weight, and "
                           "the teacher's colour head there as the prior the colour starts from; "
                           "points: the teacher's density and appearance at each point; "
                           "composited: the points composited along the ray as the teacher "
                           "renders (its colour feature, opacity, depth)")
    grid.add_argument("--vm-surface-points", type=int, default=None,
                      help="--grid vm surface: path points coloured a ray, largest weights "
                           "first (default teacher_features.DEFAULT_SURFACE_POINTS, 4; 1: one "
                           "lookup at the expected surface)")
    grid.add_argument("--vm-density-volume", type=float, default=None, metavar="FRACTION",
                      help="--grid vm: bake the teacher's density on a dense lattice at this "
                           "fraction of its resolution (8 reads a point instead of 6 a "
                           "component: 3.1x the frame rate on horns at 1.0, which is exact, "
                           "with 3.5x the table bytes; 0.5 cost 0.56 dB untrained); default: "
                           "the density tables as they are")
    grid.add_argument("--vm-density", choices=["auto", "points", "integral"], default="auto",
                      help="--grid vm: the density along a ray as point samples at the N path "
                           "points (default N 128), or integrated along z over N segments "
                           "(default N 48; forward-facing captures with surface features: a "
                           "thin surface is not missed between points, so fewer N keep the "
                           "quality; on horns 0.08 dB under 128 points at 2.0x the frame rate, "
                           "BENCHMARKS.md issue 24); auto (default): integral where it "
                           "applies, else points")
    grid.add_argument("--vm-colour", choices=["surface", "slabs"], default="surface",
                      help="--grid vm with the integral: surface (default): the appearance "
                           "read at the segments of largest weight and coloured by the "
                           "teacher's head; slabs: each slab's colour as the reference view "
                           "sees it, baked beside the integral (a multiplane image of the "
                           "teacher), so a ray reads no appearance at all")
    grid.add_argument("--vm-scale", default="auto",
                      help="--grid vm: the copied grid's resolution as a fraction of the "
                           "teacher's, or auto (default): the teacher's own, cut to about one "
                           "texel per pixel of the capture's images where it is finer")
    grid.add_argument("--grid-res", type=int, default=64, help="coarsest plane resolution")
    grid.add_argument("--grid-levels", type=int, default=2,
                      help="plane levels, resolution doubling per level")
    grid.add_argument("--grid-channels", type=int, default=8, help="features per level")
    grid.add_argument("--grid-combine", choices=["sum", "product"], default="sum",
                      help="how a level's three planes combine per point")
    grid.add_argument("--grid-lr-scale", type=float, default=None,
                      help="the grid's learning rate as a multiple of --lr (default 50 for "
                           "planes, which start random; 0 for vm: the teacher's tables used as "
                           "they are, measured best; > 0 fine-tunes them)")


def _add_student_training_options(s: argparse.ArgumentParser) -> None:
    """Adds the optimiser, ray sampling, VDC, precision, device and cadence options."""
    s.add_argument("--batch", type=int, default=2048, help="rays per step (default 2048)")
    s.add_argument("--lr", type=float, default=5e-4, help="learning rate (default 5e-4)")
    s.add_argument("--no-ovs", action="store_true", help="rays from training cameras only")
    s.add_argument("--poses-per-batch", type=int, default=16,
                   help="camera poses each batch's rays are drawn from")
    s.add_argument("--no-vdc", action="store_true", help="no volume density constraint")
    s.add_argument("--vdc-weight", type=float, default=0.1,
                   help="weight of the volume density constraint (default 0.1)")
    prec = s.add_mutually_exclusive_group()
    prec.add_argument("--fp32", action="store_true", help="no bf16 autocast")
    prec.add_argument("--bf16", action="store_true",
                      help="bf16 autocast of the MLP (default: only on CPUs with AMX)")
    add_photo_phase_options(s, default_fraction=0.0)
    s.add_argument("--device", default="auto",
                   help="auto (CUDA when present), cpu, cuda or cuda:N")
    s.add_argument("--eval-every", type=int, default=1000,
                   help="steps between held-out evaluations (default 1000)")
    s.add_argument("--checkpoint-every", type=int, default=500,
                   help="steps between checkpoints (default 500)")


def _add_ray_bank_options(s: argparse.ArgumentParser) -> None:
    """Adds the ray-bank group (--bank-*, --teacher-threads, --mining)."""
    bank = s.add_argument_group("ray bank (teacher rays rendered in the background while the "
                                "student trains; train/ray_bank.py)")
    bank.add_argument("--bank-mb", type=float, default=256.0,
                      help="memory bound of the bank in MiB (default 256: ~0.9 M rays)")
    bank.add_argument("--bank-max-uses", type=int, default=4,
                      help="no teacher ray is handed out more often than this (1: fresh rays "
                           "every step, the teacher's full cost)")
    bank.add_argument("--bank-refill", choices=["lockstep", "adaptive"], default="lockstep",
                      help="lockstep: batch/max-uses fresh rays a step, deterministic per seed; "
                           "adaptive: all the teacher thread renders (lower reuse, timing-dependent)")
    bank.add_argument("--teacher-threads", type=int, default=None,
                      help="torch threads of the teacher thread (default 1)")
    bank.add_argument("--mining", type=float, default=0.0,
                      help="fraction of each batch drawn in proportion to the student's error "
                           "(hard-ray mining, 0..1)")


def _add_size_search_options(s: argparse.ArgumentParser) -> None:
    """Adds the size-search group (--size auto and its goals and limits)."""
    size = s.add_argument_group("size search (--size auto: model no more than the scene needs)")
    size.add_argument("--size", choices=["fixed", "auto"], default="fixed",
                      help="fixed: --depth/--width/--K/--samples; auto: short runs from small to "
                           "large pick them (recorded in the metrics file)")
    size.add_argument("--max-loss", type=float, default=0.5,
                      help="auto: stop growing when the next size gains less than this (dB)")
    goal = size.add_mutually_exclusive_group()
    goal.add_argument("--target-psnr", type=float, default=None,
                      help="auto: the cheapest size reaching this held-out PSNR on its short run")
    goal.add_argument("--target-fps", type=float, default=None,
                      help="auto: only sizes at least this fast (onnxruntime, one test frame)")
    size.add_argument("--search-steps", type=int, default=500, help="auto: steps per short run")
    size.add_argument("--patience", type=int, default=2,
                      help="auto: stop after this many sizes in a row gain less than --max-loss")
    size.add_argument("--search-encoding", action="store_true",
                      help="auto: then also try fewer path points (1/2, 1/4) and octaves (-2, -4) "
                           "at the chosen size; keep the cheapest within --max-loss")
    size.add_argument("--size-ladder", default=None,
                      help="auto: candidates DxWxKxS,... (default: 2x64x4x32 .. 8x384x12x64)")


def _add_upsampler_parser(sub) -> None:
    """Adds ``upsampler``: the student to extend, the factor and its training options."""
    u = sub.add_parser("upsampler", help="teach a trained student to render frames from an "
                       "f-times smaller ray map (f^2 fewer network evaluations per frame)")
    u.add_argument("student", help="student checkpoint (nerdf-train student)")
    u.add_argument("--data", required=True,
                   help="the dataset the student was trained on (training poses, held-out views)")
    add_output(u, "student checkpoint to write, with its upsampler (atomically)", required=True)
    u.add_argument("--upsample", type=int, default=4,
                   help="f: one network evaluation per f x f pixels (2, 3, 4, 6 or 8; default 4)")
    u.add_argument("--channels", type=int, default=24, help="upsampler convolution width "
                   "(default 24)")
    u.add_argument("--frames", type=int, default=24,
                   help="fresh training-like poses the full-resolution student renders as "
                        "targets (default 24)")
    u.add_argument("--steps", type=int, default=400, help="upsampler steps (default 400)")
    u.add_argument("--texture", type=int, default=0, metavar="C",
                   help="C channels of a learned texture read at every pixel's surface point "
                        "(train/frame_texture.py): detail finer than the blocks (default 0: none)")
    u.add_argument("--shading-slabs", type=int, default=0, metavar="K",
                   help="shade every pixel with the baked slab colours of the K slabs its "
                        "block's ray found the most light in (a student trained with "
                        "--vm-colour slabs; train/upsampler.slab_shading); the blocks then "
                        "only carry the student's smooth correction (default 0: off)")
    u.add_argument("--photos", type=int, default=0,
                   help="training photos used as targets as well, at their own poses, evenly "
                        "spaced (default 0: the student's renders only)")
    _add_run_options(u)
    _add_scene_options(u)


def _load_data(spec: str, args):
    """(dataset with its pose distribution, the built-in scene's analytic teacher or None)."""
    from nerdf.train import builtin
    from nerdf.train.scene_spec import BuiltinOptions, load_scene

    w, h = parse_wxh(args.scene_size, "--scene-size")
    if args.test_views is not None and args.test_views < 1:
        raise ValueError(f"--test-views must be >= 1, got {args.test_views}")
    loaded = load_scene(spec, factor=args.factor,
                        distortion=distortion_policy(args),
                        test_views=args.test_views,
                        builtin_options=BuiltinOptions(args.cache or builtin.DEFAULT_CACHE,
                                                       args.scene_views, w, h, args.seed))
    return loaded.dataset, loaded.analytic


# Beyond these the planes' memory (3 x C x r^2 floats per level) outgrows a CPU student.
MAX_GRID_RES = 2048
MAX_GRID_LEVELS = 8


def _check_bank_flags(args) -> None:
    """The ray bank's and the fine-tune's flags, checked before any data is loaded."""
    if args.teacher_cache is not None:
        raise ValueError("--teacher-cache was replaced by the ray bank: use --bank-max-uses N "
                         "(how often a teacher ray may be reused) and --bank-mb")
    check_photo_phase_options(args)
    if not 0.0 <= args.mining <= 1.0:
        raise ValueError(f"--mining must be in 0..1, got {args.mining}")
    if not 1 <= args.bank_max_uses <= 1000:
        raise ValueError(f"--bank-max-uses must be in 1..1000, got {args.bank_max_uses}")
    if not args.bank_mb > 0:
        raise ValueError(f"--bank-mb must be > 0, got {args.bank_mb}")
    if args.teacher_threads is not None and args.teacher_threads < 1:
        raise ValueError(f"--teacher-threads must be >= 1, got {args.teacher_threads}")


def _check_grid_flags(args) -> None:
    """Clear errors naming the flag, before anything is loaded."""
    if not 2 <= args.grid_res <= MAX_GRID_RES:
        raise ValueError(f"--grid-res must be in 2..{MAX_GRID_RES}, got {args.grid_res}")
    if not 1 <= args.grid_levels <= MAX_GRID_LEVELS:
        raise ValueError(f"--grid-levels must be in 1..{MAX_GRID_LEVELS}, got {args.grid_levels}")
    if args.grid_res * 2 ** (args.grid_levels - 1) > MAX_GRID_RES:
        raise ValueError(f"--grid-res {args.grid_res} with --grid-levels {args.grid_levels} makes "
                         f"a finest level above {MAX_GRID_RES}")
    if args.grid_channels < 1:
        raise ValueError(f"--grid-channels must be >= 1, got {args.grid_channels}")
    if args.grid_lr_scale is not None and not (0 <= args.grid_lr_scale < float("inf")):
        raise ValueError(f"--grid-lr-scale must be a number >= 0 (0 freezes the grid), got "
                         f"{args.grid_lr_scale}")


def run_student(args, choose_size: Callable | None = None) -> int:
    """``nerdf-train student``; ``choose_size`` runs ``--size auto`` (app/choose_size.py)."""
    import torch

    from nerdf.train.distill import HeldOut, distill
    from nerdf.train.distributed import init_distributed, shutdown

    _check_grid_flags(args)
    _check_bank_flags(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    dataset, teacher = _load_student_sources(args)
    train_cams, train_images = dataset.subset("train")
    test_cams, test_images = dataset.subset("test")
    depths = None
    if dataset.depths is not None:
        depths = dataset.depths[dataset.split["test"]]
    student_cfg = _student_config(args, teacher, dataset)
    if args.poses_per_batch < 1:
        raise ValueError(f"--poses-per-batch must be >= 1, got {args.poses_per_batch}")
    steps = args.steps if args.steps or args.minutes else 20000
    extra: dict = {}
    if args.size == "auto":
        if choose_size is None:
            raise ValueError("--size auto exports and times its candidates: run it through the "
                             "nerdf-train command (nerdf.app.cli_train)")
        student_cfg, extra["size_search"] = choose_size(args, teacher, train_cams, test_cams,
                                                        test_images, dataset.scene, student_cfg)
    cfg = _distill_config(args, steps)
    dist = init_distributed()
    update, close = _progress_bar(steps, f"student ({args.head})", dist.is_main and not args.quiet)
    try:
        metrics, _ = distill(teacher, train_cams, HeldOut(test_cams, test_images, depths),
                          dataset.scene, student_cfg, cfg, args.output, resume=args.resume,
                          dist=dist, progress=update,
                          extra_metrics={"source": args.scene or args.teacher,
                                         "data": str(args.data or args.scene), **extra},
                          log=lambda m: print(m, file=sys.stderr), train_images=train_images)
    finally:
        close()
        shutdown(dist)
    if dist.is_main:
        _report_student(args, metrics)
    return 0


def _load_student_sources(args):
    """(dataset, teacher): --scene's data with its analytic teacher, or --data and --teacher."""
    from nerdf.train.teachers import load_teacher

    if args.scene:
        return _load_data(args.scene, args)
    if not args.data:
        raise ValueError("--data is required with --teacher (held-out views and poses)")
    dataset, _ = _load_data(args.data, args)
    return dataset, load_teacher(args.teacher)


def _student_config(args, teacher, dataset):
    """The StudentConfig of the flags, their defaults (which depend on --grid) filled into args."""
    from nerdf.train.student import ENCODING_DEFAULTS, GRID_LR_SCALES, StudentConfig
    from nerdf.train.teacher_features import (
        DEFAULT_INTEGRAL_SEGMENTS,
        DEFAULT_SURFACE_POINTS,
        integral_applies,
        reference_view,
        vm_config_for_capture,
    )

    if args.grid == "auto":   # the teacher's own tables where it has them
        args.grid = "vm" if getattr(teacher, "config", {}).get("type") == "grid" else "planes"
    if args.grid_lr_scale is None:
        args.grid_lr_scale = GRID_LR_SCALES[args.grid]
    if args.vm_density == "integral" and args.grid != "vm":
        raise ValueError("--vm-density integral reads the teacher's tables: it needs --grid vm "
                         "(or auto with a grid teacher)")
    if args.vm_density == "auto":   # recorded resolved, so the run says which density it had
        args.vm_density = ("integral" if args.grid == "vm" and integral_applies(
            dataset.scene.kind, args.vm_features, args.vm_density_volume) else "points")
    integral = args.vm_density == "integral"
    if args.vm_colour == "slabs" and not integral:
        raise ValueError("--vm-colour slabs colours the density integral's slabs: it needs "
                         "--vm-density integral (a forward-facing capture)")
    defaults = ENCODING_DEFAULTS[args.grid]
    if args.n_points is None:
        args.n_points = DEFAULT_INTEGRAL_SEGMENTS if integral else defaults["n_points"]
    vm = None
    if args.grid == "vm":   # an integral has one segment a path point
        vm = vm_config_for_capture(teacher, dataset.scene.kind, dataset.width, dataset.height,
                                   _vm_scale(args.vm_scale), args.vm_features,
                                   DEFAULT_SURFACE_POINTS if args.vm_surface_points is None
                                   else args.vm_surface_points, args.vm_density_volume,
                                   args.n_points if integral else None,
                                   reference_view(dataset.scene.ndc)
                                   if args.vm_colour == "slabs" else None)
    if args.encoding is None:
        args.encoding = defaults["encoding"]
    return StudentConfig(head=args.head, depth=args.depth, width=args.width,
                         n_fourier=args.n_fourier, n_points=args.n_points,
                         n_samples=args.n_samples, pe_freqs=args.pe_freqs,
                         sh_degrees=args.sh_degrees, density_activation=args.density,
                         encoding=args.encoding, grid=args.grid, grid_res=args.grid_res,
                         grid_levels=args.grid_levels, grid_channels=args.grid_channels,
                         grid_combine=args.grid_combine, grid_lr_scale=args.grid_lr_scale, vm=vm)


def _distill_config(args, steps: int | None):
    """The DistillConfig of the training, ray-bank and device flags."""
    from nerdf.train.distill import DistillConfig

    return DistillConfig(steps=steps, minutes=args.minutes, batch_rays=args.batch, lr=args.lr,
                         vdc_weight=0.0 if args.no_vdc else args.vdc_weight, ovs=not args.no_ovs,
                         bf16=False if args.fp32 else (True if args.bf16 else None),
                         poses_per_batch=args.poses_per_batch, eval_every=args.eval_every,
                         checkpoint_every=args.checkpoint_every, bank_mb=args.bank_mb,
                         bank_max_uses=args.bank_max_uses, bank_refill=args.bank_refill,
                         teacher_threads=args.teacher_threads, mining=args.mining, seed=args.seed,
                         device=args.device, finetune=args.finetune,
                         finetune_teacher_every=args.finetune_teacher_every)


def _report_student(args, metrics: dict) -> None:
    """Prints the JSON summary on stdout and the student-against-teacher line on stderr."""
    print(json.dumps({"output": str(args.output), **metrics["held_out"],
                      "teacher_psnr": metrics["teacher_held_out_psnr"],
                      "student_minus_teacher_db": metrics["student_minus_teacher_db"],
                      "steps": metrics["steps"], "wall_seconds": metrics["wall_seconds"]}))
    if metrics["student_minus_teacher_db"] is not None:
        print(f"student {metrics['held_out']['psnr']:.2f} dB, teacher "
              f"{metrics['teacher_held_out_psnr']:.2f} dB on the same held-out views: "
              f"student_minus_teacher_db {metrics['student_minus_teacher_db']:+.2f}",
              file=sys.stderr)


def _vm_scale(text: str) -> float | str:
    """--vm-scale: "auto" (the capture's images decide) or a fraction in (0, 1]."""
    if str(text).strip().lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"--vm-scale must be auto or a number in (0, 1], got {text!r}") from None


def _grid_teacher_options(args) -> dict | None:
    """The grid teacher's schedule flags as ``train_options`` overrides (None: all defaults)."""
    opts: dict = {}
    grid_only = [name for name, value in (("--tv", args.tv), ("--distortion", args.distortion),
                                          ("--upsample-at", args.upsample_at),
                                          ("--res-final", args.res_final)) if value is not None]
    if grid_only and args.model != "grid":
        raise ValueError(f"{grid_only[0]} is a grid teacher option; --model nerf has no grid")
    if args.tv is not None:
        if not args.tv >= 0:
            raise ValueError(f"--tv must be >= 0, got {args.tv}")
        opts.update(tv_density=args.tv, tv_app=args.tv)
    if args.distortion is not None:
        if not args.distortion >= 0:
            raise ValueError(f"--distortion must be >= 0, got {args.distortion}")
        opts["distortion"] = args.distortion
    if args.upsample_at is not None:
        try:
            fractions = [float(f) for f in args.upsample_at.split(",") if f.strip()]
        except ValueError:
            raise ValueError(f"--upsample-at must be comma-separated fractions, "
                             f"got {args.upsample_at!r}") from None
        increasing = all(a < b for a, b in zip(fractions, fractions[1:]))
        if not fractions or not increasing or not all(0 < f < 1 for f in fractions):
            raise ValueError(f"--upsample-at must be increasing fractions in (0, 1), "
                             f"got {args.upsample_at!r}")
        opts["upsample_at"] = fractions
    return opts or None


def _grid_teacher_config(args) -> dict | None:
    """--res-final as a grid config override (None: the scene kind's default)."""
    if args.res_final is None:
        return None
    try:
        res = [int(r) for r in args.res_final.split(",")]
    except ValueError:
        res = []
    if len(res) != 3 or min(res) < 2:
        raise ValueError(f"--res-final must be three integers >= 2 like 576,576,224, got "
                         f"{args.res_final!r}")
    return {"res_final": res}


def run_teacher(args) -> int:
    import torch

    from nerdf.train.teacher_training import train_teacher

    train_options = _grid_teacher_options(args)   # checked before the data is read
    config = _grid_teacher_config(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    dataset, _ = _load_data(args.data, args)
    options = {k: v for k, v in {"batch_rays": args.batch, "lr": args.lr,
                                 "eval_every": args.eval_every}.items() if v is not None}
    metrics = train_teacher(dataset, model_type=args.model, out_path=args.output, steps=args.steps,
                            minutes=args.minutes, clock=args.clock, seed=args.seed,
                            resume=args.resume, log=(lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr)),
                            train_options=train_options, config=config, **options)
    print(json.dumps({"output": str(args.output),
                      **{k: v for k, v in metrics.items() if isinstance(v, (int, float, str))}}))
    return 0


def run_upsampler(args) -> int:
    import torch

    from nerdf.train.checkpoint import build_checkpoint, check_writable, save_checkpoint, write_json
    from nerdf.train.distill import HeldOut, load_student
    from nerdf.train.upsampler import FACTORS, UpsamplerConfig, train_upsampler

    if args.upsample not in FACTORS[1:]:
        raise ValueError(f"--upsample must be one of {', '.join(map(str, FACTORS[1:]))}, "
                         f"got {args.upsample}")
    for name in ("channels", "frames", "steps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.photos < 0:
        raise ValueError(f"--photos must be >= 0, got {args.photos}")
    if args.texture < 0:
        raise ValueError(f"--texture must be >= 0, got {args.texture}")
    if args.shading_slabs < 0:
        raise ValueError(f"--shading-slabs must be >= 0, got {args.shading_slabs}")
    if args.threads:
        torch.set_num_threads(args.threads)
    check_writable(args.output)
    student, ckpt = load_student(args.student)
    if student.upsampler is not None:
        raise ValueError(f"{args.student}: this student already has an upsampler "
                         f"(upsample {student.config.upsample}); give the one it was made from")
    dataset, _ = _load_data(args.data, args)
    train_cams, train_images = dataset.subset("train")
    test_cams, test_images = dataset.subset("test")
    rig = "forward" if student.scene.kind == "ndc" else "orbit"
    cfg = UpsamplerConfig(factor=args.upsample, channels=args.channels, frames=args.frames,
                          steps=args.steps, seed=args.seed, photos=args.photos,
                          texture=args.texture, shading_slabs=args.shading_slabs)
    log = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr))
    metrics = train_upsampler(student, train_cams, rig, cfg, HeldOut(test_cams, test_images), log,
                              train_images=train_images)
    record = {**ckpt.get("metrics", {}), "upsampler": metrics}
    save_checkpoint(args.output, build_checkpoint(
        "student", {"type": "student", **student.config.to_dict()}, student.scene.to_dict(),
        student.state_dict(), step=ckpt.get("step", 0), metrics=record,
        train={"upsampler": {**cfg.__dict__, "from": str(args.student)}}))
    write_json(Path(args.output).with_name(Path(args.output).name + ".metrics.json"), record)
    print(json.dumps({"output": str(args.output), **metrics}))
    return 0


def dispatch(args: argparse.Namespace, choose_size: Callable | None = None) -> int:
    """Run the subcommand that ``build_parser()`` parsed into ``args``; errors raise."""
    if args.command == "student":
        return run_student(args, choose_size)
    return {"teacher": run_teacher, "upsampler": run_upsampler}[args.command](args)
