"""Command-line options shared by the commands that load captures or distil students
(nerdf-train, nerdf-data, nerdf-pipeline), written once so that each means the same everywhere."""

from __future__ import annotations

import argparse


def add_loading_options(parser: argparse.ArgumentParser) -> None:
    """--factor and --ignore-distortion: how a dataset's photos are loaded."""
    parser.add_argument("--factor", type=int, default=None,
                        help="image downscale factor (default: LLFF at 8, any capture above "
                             "1600 px on the long side brought under it; 1: full resolution)")
    parser.add_argument("--ignore-distortion", action="store_true",
                        help="train on photos with lens distortion or a fisheye flag as if they "
                             "were pinhole (default: undistort them on load)")


def distortion_policy(args: argparse.Namespace) -> str:
    """datasets.load_dataset's ``distortion`` for the parsed --ignore-distortion."""
    return "ignore" if args.ignore_distortion else "undistort"


def add_sfm_options(parser: argparse.ArgumentParser) -> None:
    """--camera-model and --focal: the camera structure from motion fits to plain photos."""
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL",
                        help="COLMAP camera model shared by all photos (default SIMPLE_RADIAL; "
                             "SIMPLE_PINHOLE for undistorted or rendered images)")
    parser.add_argument("--focal", type=float, default=None,
                        help="the photos' focal length in pixels, when known (held fixed; "
                             "default: estimated, starting from EXIF or 1.2 x the long side)")


def add_photo_phase_options(parser: argparse.ArgumentParser, default_fraction: float) -> None:
    """--finetune and --finetune-teacher-every: the student's final phase on the real photos."""
    parser.add_argument("--finetune", type=float, default=default_fraction,
                        help="final fraction of the student's budget trained on the real "
                             f"training pixels (colour only), 0..0.9 (default {default_fraction:g}"
                             "; 0: the teacher's labels only)")
    parser.add_argument("--finetune-teacher-every", type=int, default=0,
                        help="in that final fraction every k-th step still takes the teacher's "
                             "rays (colour and the VDC), which keeps the density's shape; 0: "
                             "photos only")


def check_photo_phase_options(args: argparse.Namespace) -> None:
    """Raises ValueError naming the flag when --finetune or --finetune-teacher-every is out of range."""
    if not 0.0 <= args.finetune <= 0.9:
        raise ValueError(f"--finetune must be in 0..0.9, got {args.finetune}")
    if args.finetune_teacher_every < 0:
        raise ValueError(f"--finetune-teacher-every must be >= 0, got {args.finetune_teacher_every}")
