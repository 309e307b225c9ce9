"""nerdf-render: render the frames of a pose file with a nerdf model (torch-free).

    nerdf-render POSE -m scene.onnx -o frames/ [--provider cpu|cuda|tensorrt|openvino|auto]
                 [--format png|exr] [--depth] [--threads N] [--chunk N] [--width W] [--height H]
                 [--video out.mp4 [--fps F]] [--reuse [--reuse-max-age N]]
                 [--refine-with ray.onnx [--refine-fraction F]] [--json] [--quiet] [--debug]
    nerdf-render --info -m scene.onnx

POSE is any format runtime.poses reads (our camera JSON, Blender / nerfstudio transforms,
nerfstudio camera_path, LLFF poses_bounds.npy); intrinsics and size it leaves out come from the
model's default camera, and --width/--height rescale every camera. Without --width/--height, files
whose sizes are the capture's photos (LLFF poses_bounds.npy hwf, a transforms.json's w/h) render at
the model's training resolution (its default camera; one stderr line says so); our camera JSON's
width/height and a camera_path's render_width/height are render requests and are kept.

--reuse renders a path by reprojecting each frame from the previous one (its depth) and
evaluating only the pixels that cannot be trusted (runtime/reprojection.py); --json then reports
the fraction of pixels evaluated ("reuse"). Frame models (upsample > 1) render every frame whole.

--refine-with RAY_MODEL, with a frame model as -m, renders again the pixels where the upsampled
colour changes fastest (--refine-fraction of them, default 0.1) with that per-ray model of the
same scene, one ray a pixel (runtime/refinement.py).

--video PATH also writes the frames as an H.264 mp4 (runtime.video, PyAV: the ``video`` extra),
at --fps when given, else the pose file's own ``fps`` (camera_path.json, our camera list), else
30. With --video, -o is optional (no image files then). The video is written through a temp file
and renamed when complete: a failure leaves no partial file.

Pose frames (--pose-frame, default auto): a model is trained in the frame its loader moved the
capture into and carries that similarity (scene.world_from_file). The capture's own files (LLFF
poses_bounds.npy, Blender / nerfstudio transforms*.json, nerfstudio camera_path.json) are read in
the capture's frame and mapped through it; our camera JSON, and camera paths nerdf wrote
("nerdf_frame": "model"), are in the model's frame. --pose-frame model|capture overrides that.
A model without world_from_file (older exports) reads every file in its own frame. The frame used
is named on stderr and in --json ("pose_frame").

Outputs in OUTDIR: frame_00000.png ... (8-bit rgb), or frame_00000.exr ... (float R, G, B,
A = opacity, Z = depth); with --depth also depth_00000.png ... (colour-mapped inverse depth,
near = bright, one range for the whole path so a video does not flicker). Every pose is parsed
before anything is rendered, so a bad pose file writes nothing; each image is written atomically.

Exit status: 0 done, 2 bad input (pose file, model file, provider, arguments), 1 internal error.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

from .cli_common import (
    EXIT_BAD_INPUT,
    add_debug,
    add_output,
    add_quiet,
    add_threads,
    add_version,
    emit,
    positive_int,
    run_command,
)
from .pose_stats import RISK_3DB, RISK_INSIDE, risk_level
from .poses import CAPTURE_FORMATS, POSE_FRAMES
from .refinement import DEFAULT_FRACTION as DEFAULT_REFINE_FRACTION

PROG = "nerdf-render"
FORMATS = ("png", "exr")
DEFAULT_FPS = 30.0
RISK_LIST = 5            # frames named in the warning


def build_parser() -> argparse.ArgumentParser:
    from .model import DEFAULT_CHUNK, PARALLEL_CHOICES, PROVIDER_CHOICES

    p = argparse.ArgumentParser(prog=PROG, description="Render the cameras of a pose file with a "
                                "nerdf model (ONNX), or print the model's metadata with --info.")
    add_version(p)
    p.add_argument("pose", nargs="?", help="pose file (camera JSON, transforms.json, "
                   "camera_path.json, poses_bounds.npy)")
    p.add_argument("-m", "--model", required=True, help="model file written by nerdf-export")
    add_output(p, "output folder (created if missing)")
    p.add_argument("--provider", default="cpu", choices=PROVIDER_CHOICES,
                   help="onnxruntime execution provider (default cpu; a GPU provider that is not "
                        "active is an error, never a silent CPU fallback)")
    p.add_argument("--format", default="png", choices=FORMATS, help="image format (default png)")
    p.add_argument("--depth", action="store_true",
                   help="also write colour-mapped depth PNGs (depth_00000.png ...)")
    p.add_argument("--reuse", action="store_true",
                   help="on a camera path, reproject the previous frame by its depth and "
                        "evaluate only the pixels it cannot give (runtime/reprojection.py); "
                        "about 2x the frame rate at ~42 dB from the full render")
    p.add_argument("--reuse-max-age", type=positive_int, default=None,
                   help="with --reuse: frames a reused colour may be carried before it is "
                        "evaluated again (default 4; higher is faster and blurrier)")
    p.add_argument("--refine-with", metavar="RAY_MODEL",
                   help="with a frame model (-m, upsample > 1): render again, one ray a pixel, "
                        "the pixels where its upsampled colour changes fastest, with this "
                        "per-ray model of the same scene (runtime/refinement.py; on horns x2 "
                        "with 10%% refined: 0.60 dB under the full-resolution student instead "
                        "of 1.17, at 1.8x its frame rate)")
    p.add_argument("--refine-fraction", type=float, default=None,
                   help="with --refine-with: the share of pixels rendered again, in (0, 1] "
                        "(default 0.1)")
    p.add_argument("--video", metavar="PATH",
                   help="also write the frames as an H.264 mp4 (needs the video extra: "
                        "pip install 'nerdf[video]'); -o is then optional")
    p.add_argument("--fps", type=float, default=None,
                   help=f"video frame rate (default: the pose file's fps, else {DEFAULT_FPS:g})")
    add_threads(p)
    p.add_argument("--parallel", choices=PARALLEL_CHOICES, default="auto",
                   help="how the CPU threads are used: chunks (several one-thread calls on "
                        "parts of a frame at once), ops (onnxruntime splits each operator) or "
                        "auto (default: chunks with several threads)")
    p.add_argument("--chunk", type=positive_int, default=DEFAULT_CHUNK,
                   help=f"rays per onnxruntime call (default {DEFAULT_CHUNK}; memory grows with it)")
    p.add_argument("--width", type=positive_int, help="render width (intrinsics scale with it)")
    p.add_argument("--height", type=positive_int, help="render height (intrinsics scale with it)")
    p.add_argument("--pose-frame", default="auto", choices=POSE_FRAMES,
                   help="frame of the poses in POSE: 'capture' (the capture's own frame, mapped "
                        "through the model's world_from_file), 'model' (the frame the model was "
                        "trained in), or 'auto' (default: capture for LLFF / Blender / nerfstudio "
                        "files when the model carries world_from_file, else model)")
    p.add_argument("--ignore-distortion", action="store_true",
                   help="render the pinhole part (fx, fy, cx, cy) of capture cameras that have "
                        "lens distortion or a fisheye flag (default: refuse them, since the "
                        "renderer makes pinhole views)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--info", action="store_true", help="print the model's metadata as JSON and exit")
    add_quiet(p, "no progress line")
    add_debug(p)
    return p


def _progress(enabled: bool, total: int) -> tuple[Callable[[int, float], None], Callable[[], None]]:
    """A one-line stderr progress display: (update(done, fps), close())."""
    interactive = enabled and sys.stderr.isatty()
    state = {"shown": False}

    def update(done: int, fps: float) -> None:
        if not enabled:
            return
        width = 24
        filled = int(width * done / max(total, 1))
        line = f"{PROG}: [{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames  {fps:.2f} fps"
        if interactive:
            print("\r" + line, end="", file=sys.stderr, flush=True)
            state["shown"] = True
        elif done == total or done == 1:
            print(line, file=sys.stderr, flush=True)

    def close() -> None:
        if state["shown"]:
            print(file=sys.stderr, flush=True)

    return update, close


def _training_size(cameras, model, args: argparse.Namespace, pose_format: str):
    """Without --width/--height, cameras whose size is the capture's (CAPTURE_SIZED_FORMATS) render
    at the model's training resolution; says so on stderr when that changed a size."""
    from .poses import CAPTURE_SIZED_FORMATS, at_size

    train = model.default_camera
    if args.width is not None or args.height is not None or train is None:
        return cameras
    if pose_format not in CAPTURE_SIZED_FORMATS:
        return cameras
    sized = at_size(cameras, train.width, train.height, str(args.pose))
    if not args.quiet and any((a.width, a.height) != (b.width, b.height)
                              for a, b in zip(cameras, sized)):
        print(f"{PROG}: {args.pose}: rendering at {sized[0].width}x{sized[0].height}, the model's "
              f"training resolution (the file's cameras are {cameras[0].width}x"
              f"{cameras[0].height}, the capture's photos); --width/--height choose another",
              file=sys.stderr)
    return sized


def _open_video(args: argparse.Namespace, file_fps):
    """A VideoWriter for --video (fps: --fps, else the pose file's ``file_fps``, else
    DEFAULT_FPS), or None. Opened before anything renders, so a bad path or a missing PyAV fails
    at once."""
    if not args.video:
        return None
    from .video import VideoWriter, check_fps, check_path

    check_path(args.video)
    if args.fps is not None:
        fps = check_fps(args.fps, "--fps")
    else:
        fps = DEFAULT_FPS if file_fps is None else check_fps(file_fps, f"{args.pose}: fps")
    folder = Path(args.video).parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(f"{args.video}: cannot create the folder {folder} "
                      f"({err.strerror or err})") from None
    return VideoWriter(args.video, fps=fps)


def pose_risks(model, cameras) -> list[float] | None:
    """pose_risk of every camera, or None when the model carries no (usable) pose statistics."""
    dist = model.scene.pose_distribution
    if not dist:
        return None
    from .pose_stats import pose_risk

    try:
        return [float(pose_risk(dist, cam.c2w)) for cam in cameras]
    except ValueError as err:
        print(f"{PROG}: warning: {model.path.name}: scene.pose_distribution is unusable ({err}); "
              f"pose risk not checked", file=sys.stderr)
        return None


def _warn_risk(risks: list[float] | None, cameras, pose: str) -> None:
    if not risks:
        return
    far = [i for i, r in enumerate(risks) if r > RISK_INSIDE]
    if not far:
        return
    worst = max(far, key=lambda i: risks[i])
    named = ", ".join(str(i) for i in far[:RISK_LIST]) + (", ..." if len(far) > RISK_LIST else "")
    expect = (f"pose risk >= {RISK_3DB:g} lost 3 dB or more in the calibration"
              if risks[worst] >= RISK_3DB else "expect artefacts there")
    print(f"{PROG}: warning: {pose}: {len(far)} of {len(cameras)} frames lie outside the training "
          f"poses (pose risk > {RISK_INSIDE:g}; max {risks[worst]:.2f} at frame {worst}; frames "
          f"{named}); {expect}", file=sys.stderr)


def _report_frame(poses, args: argparse.Namespace, model) -> None:
    """One stderr line naming the frame the poses were read in (and a warning when a capture's
    own file has to be read in the model's frame because the model lacks world_from_file)."""
    if (poses.frame == "model" and poses.format in CAPTURE_FORMATS and args.pose_frame == "auto"
            and model.scene.world_from_file is None):
        print(f"{PROG}: warning: {args.pose}: {poses.format} poses are normally in the capture's "
              f"frame, but {model.path.name} carries no world_from_file (exported before it was "
              f"recorded?); reading them in the model's frame", file=sys.stderr)
    elif not args.quiet:
        how = ("capture's frame, mapped by the model's world_from_file" if poses.frame == "capture"
               else "model's frame")
        print(f"{PROG}: {args.pose}: {poses.format}, poses read in the {how} (--pose-frame "
              f"{args.pose_frame})", file=sys.stderr)


def _render(args: argparse.Namespace) -> int:
    """``nerdf-render``: --info, or every pose rendered to images and/or a video; the exit status."""
    from .model import NerdfModel

    model = NerdfModel.open(args.model, provider=args.provider, threads=args.threads,
                            parallel=args.parallel)
    for warning in model.warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr)
    if args.info:
        info = {"file": Path(args.model).name, "providers": model.providers,
                **model.metadata_json()}
        emit(json.dumps(info, indent=2))
        return 0
    out_dir = _output_folder(args)
    poses, cameras, risks = _load_cameras(args, model)
    reuse = _frame_reuse(args, model)        # both checked before anything is written
    refiner = _frame_refiner(args, model)

    video = _open_video(args, poses.fps)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    render = reuse.render if reuse is not None else (
        lambda cam: (refiner or model).render_camera(cam, chunk=args.chunk))
    update, close = _progress(not args.quiet, len(cameras))
    start = time.perf_counter()
    try:
        outputs, depth_outputs, render_s = _render_frames(cameras, render, args, out_dir, video,
                                                          update)
        if video is not None:
            video.close()
    finally:
        close()
        if video is not None:
            video.abort()  # after close() a no-op; after an error it drops the temp file
    wall = time.perf_counter() - start
    summary = _summary(args, model, poses, cameras, risks, video, reuse, refiner,
                       outputs=outputs, depth_outputs=depth_outputs, render_s=render_s, wall=wall)
    if args.json:
        emit(json.dumps(summary))
    elif not args.quiet:
        where = " and ".join(([f"{len(outputs)} frames to {out_dir}"] if out_dir else [])
                             + ([f"{video.path} ({video.fps:g} fps)"] if video else []))
        print(f"{PROG}: wrote {where} ({summary['mean_fps']:.2f} fps rendering, "
              f"{model.provider})", file=sys.stderr)
    return 0


def _output_folder(args: argparse.Namespace) -> Path | None:
    """The -o folder (None with --video alone), after the checks of what is to be written."""
    if not args.pose:
        raise ValueError("a POSE file is required (or --info)")
    if not args.output and not args.video:
        raise ValueError("-o/--output OUTDIR (or --video PATH) is required")
    out_dir = Path(args.output) if args.output else None
    if out_dir is not None and out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"{out_dir}: output exists and is not a folder")
    if args.fps is not None and not args.video:
        raise ValueError("--fps is the frame rate of --video; give --video PATH too")
    return out_dir


def _load_cameras(args: argparse.Namespace, model):
    """(the parsed pose file, its cameras at the size to render, their pose risks or None)."""
    from .poses import load_pose_file

    # Parse and check every pose before rendering or creating anything.
    poses = load_pose_file(args.pose, frame=args.pose_frame,
                           world_from_file=model.scene.world_from_file,
                           default_camera=model.scene.default_camera,
                           width=args.width, height=args.height,
                           lens="pinhole" if args.ignore_distortion else "refuse")
    cameras = poses.cameras
    _report_frame(poses, args, model)
    risks = pose_risks(model, cameras)
    _warn_risk(risks, cameras, args.pose)
    return poses, _training_size(cameras, model, args, poses.format), risks


def _frame_reuse(args: argparse.Namespace, model):
    """A FrameReuse for --reuse (runtime/reprojection.py), or None."""
    if args.reuse_max_age is not None and not args.reuse:
        raise ValueError("--reuse-max-age goes with --reuse")
    if not args.reuse:
        return None
    from .reprojection import FrameReuse, ReuseSettings

    settings = ReuseSettings(**({"max_age": args.reuse_max_age} if args.reuse_max_age else {}))
    return FrameReuse(model, settings, chunk=args.chunk)


def _frame_refiner(args: argparse.Namespace, model):
    """A FrameRefiner for --refine-with (runtime/refinement.py), or None."""
    if args.refine_fraction is not None and not args.refine_with:
        raise ValueError("--refine-fraction goes with --refine-with")
    if not args.refine_with:
        return None
    if args.reuse:
        raise ValueError("--refine-with refines a frame model's frames and --reuse reprojects a "
                         "per-ray model's: give one of them")
    from .model import NerdfModel
    from .refinement import FrameRefiner

    ray_model = NerdfModel.open(args.refine_with, provider=args.provider, threads=args.threads,
                                parallel=args.parallel)
    fraction = DEFAULT_REFINE_FRACTION if args.refine_fraction is None else args.refine_fraction
    return FrameRefiner(model, ray_model, fraction)


def _render_frames(cameras, render, args: argparse.Namespace, out_dir: Path | None, video,
                   update) -> tuple[list[str], list[str], float]:
    """(image files, depth image files, seconds spent rendering): every camera rendered, fed to
    the video and written to ``out_dir``."""
    from .images import depth_range, depth_to_png, write_exr, write_png

    outputs, depth_outputs = [], []
    render_s = 0.0
    depth_span = None
    for k, cam in enumerate(cameras):
        t0 = time.perf_counter()
        out = render(cam)
        render_s += time.perf_counter() - t0
        if video is not None:
            video.write(out["rgb"])
        if out_dir is not None:
            name = out_dir / f"frame_{k:05d}.{args.format}"
            if args.format == "png":
                write_png(name, out["rgb"])
            else:
                write_exr(name, out["rgb"], depth=out["depth"], opacity=out["opacity"])
            outputs.append(str(name))
            if args.depth:
                if depth_span is None:  # one range for the whole path: no flicker
                    depth_span = depth_range(out["depth"], out["opacity"])
                dname = out_dir / f"depth_{k:05d}.png"
                depth_to_png(dname, out["depth"], out["opacity"], *depth_span)
                depth_outputs.append(str(dname))
        update(k + 1, (k + 1) / render_s if render_s > 0 else 0.0)
    return outputs, depth_outputs, render_s


def _summary(args: argparse.Namespace, model, poses, cameras, risks, video, reuse, refiner, *,
             outputs: list[str], depth_outputs: list[str], render_s: float,
             wall: float) -> dict[str, Any]:
    """The run's summary, as --json prints it."""
    return {
        "frames": len(cameras),
        "mean_fps": len(cameras) / render_s if render_s > 0 else None,
        "wall_fps": len(cameras) / wall if wall > 0 else None,
        "provider": model.provider,
        "providers": model.providers,
        "width": cameras[0].width, "height": cameras[0].height,
        "pose_format": poses.format,
        "pose_frame": poses.frame,
        "format": args.format,
        "outputs": outputs,
        "depth_outputs": depth_outputs,
        "video": str(video.path) if video is not None else None,
        "video_fps": video.fps if video is not None else None,
        "max_pose_risk": max(risks) if risks else None,
        "pose_risk_level": risk_level(max(risks)) if risks else None,
        "pose_risks": risks,
        "pose_risk_3db": RISK_3DB,
        "seconds": wall,
        "reuse": reuse.stats.to_dict() if reuse is not None else None,
        "refine": None if refiner is None else {"model": refiner.ray_model.path.name,
                                                "fraction": refiner.fraction},
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point of nerdf-render; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # argparse: --help (0) or a usage error (2)
        return EXIT_BAD_INPUT if stop.code else 0
    return run_command(PROG, lambda: _render(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
