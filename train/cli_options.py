"""Command-line options shared by the commands that load captures (nerdf-train, nerdf-data,
nerdf-pipeline), written once so that each means the same everywhere."""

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
