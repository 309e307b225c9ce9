"""``nerdf-data``: make built-in scenes, summarise datasets, write camera paths.

    nerdf-data make-scene -o OUT --rig forward|orbit [--views 30] [--scene-size 128x96] [--seed 0]
    nerdf-data info PATH [--json] [--factor N]
    nerdf-data make-path -o OUT.json (--data PATH | --model scene.onnx) [--frames 60]
    nerdf-data sfm PHOTOS -o DATASET [--camera-model SIMPLE_RADIAL]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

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
from nerdf.train.cli_options import add_sfm_options


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nerdf-data", description=__doc__.splitlines()[0])
    add_version(parser)
    sub = parser.add_subparsers(dest="command", required=True)

    m = sub.add_parser("make-scene", help="generate a built-in procedural scene")
    _add_output(m, "output folder")
    m.add_argument("--rig", choices=["forward", "orbit", "both"], default="both",
                   help="forward-facing (LLFF layout), orbit (Blender layout) or both (default)")
    m.add_argument("--views", type=int, default=30, help="views per rig (default 30)")
    m.add_argument("--scene-size", default="128x96", help="views' WxH (default 128x96)")
    add_renamed(m, "--size", "--scene-size")
    m.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    m.add_argument("--samples", type=int, default=1024,
                   help="quadrature samples per ray (default 1024)")
    m.add_argument("--json", action="store_true", help="print JSON")

    i = sub.add_parser("info", help="summarise a dataset (LLFF, Blender, nerfstudio / "
                                    "instant-ngp, IDR / NeuS)")
    i.add_argument("path", type=Path, help="dataset folder or its pose file")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.add_argument("--factor", type=int, default=None,
                   help="image downscale factor (default: the loader's resolution defaults)")

    f = sub.add_parser("sfm", help="pose a folder of plain photos by structure from motion "
                                   "(pycolmap) and write an LLFF dataset")
    f.add_argument("photos", type=Path, help="folder of photos (png, jpg, tif)")
    add_output(f, "dataset folder to write", required=True)
    add_sfm_options(f)
    add_threads(f, "COLMAP's CPU threads")
    f.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    f.add_argument("--json", action="store_true", help="print the report as JSON")

    p = sub.add_parser("make-path", help="write a nerfstudio camera_path.json")
    _add_output(p, "camera_path.json to write")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="dataset whose training poses the path follows")
    src.add_argument("--model", type=Path, help="exported model (its training-pose metadata)")
    p.add_argument("--frames", type=int, default=60, help="cameras on the path (default 60)")
    p.add_argument("--factor", type=int, default=None, help="--data's image downscale factor")
    p.add_argument("--fps", type=float, default=24.0, help="the path's frame rate (default 24)")

    for sp in (m, i, p, f):
        add_debug(sp)
    return parser


def _add_output(parser, what: str) -> None:
    """OUT as -o/--output (every command's spelling) or, as before, the positional argument."""
    parser.add_argument("out_positional", nargs="?", type=Path, metavar="OUT",
                        help=f"{what} (or -o/--output)")
    add_output(parser, what, dest="out")


def _output(args) -> Path:
    if args.out is not None and args.out_positional is not None:
        raise ValueError(f"give the output once: OUT {args.out_positional} or -o {args.out}")
    out = args.out if args.out is not None else args.out_positional
    if out is None:
        raise ValueError(f"nerdf-data {args.command}: the output is missing (-o/--output OUT)")
    return out


def make_scene_cmd(args) -> int:
    from nerdf.train.scenes import make_scene

    w, h = parse_wxh(args.scene_size, "--scene-size")
    rigs = ["forward", "orbit"] if args.rig == "both" else [args.rig]
    results, written = [], []
    for rig in rigs:
        out = _output(args) / rig if args.rig == "both" else _output(args)
        try:
            info = make_scene(out, rig=rig, n_views=args.views, width=w, height=h,
                              seed=args.seed, n_samples=args.samples)
        except BaseException:
            import shutil
            for done in written:   # --rig both: both scenes or neither
                shutil.rmtree(done, ignore_errors=True)
            raise
        written.append(out)
        results.append({"rig": rig, "out_dir": str(out), "n_views": info["n_views"],
                        "width": w, "height": h, "near": info["near"], "far": info["far"],
                        "seconds": round(info["seconds"], 2)})
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        for r in results:
            print(f"{r['rig']:8s} {r['n_views']} views {r['width']}x{r['height']} "
                  f"near {r['near']} far {r['far']} in {r['seconds']} s -> {r['out_dir']}")
    return 0


def info_cmd(args) -> int:
    from nerdf.train.dataset_summary import format_summary, summary

    s = summary(args.path, factor=args.factor)
    print(json.dumps(s, indent=2) if args.json else format_summary(s))
    return 0


def make_path_cmd(args) -> int:
    import numpy as np

    from nerdf.runtime.camera_paths import capture_path
    from nerdf.runtime.cameras import Camera
    from nerdf.runtime.poses import write_camera_path

    if args.data is not None:
        from nerdf.train.datasets import load_dataset

        dataset = load_dataset(args.data, factor=args.factor)
        cams, _ = dataset.subset("train")
        kind, scene = dataset.scene.kind, dataset.scene
    else:
        from nerdf.runtime.model import NerdfModel

        model = NerdfModel.open(args.model)
        dist = model.scene.pose_distribution
        if not dist or "c2ws" not in dist:
            raise ValueError(f"{args.model}: metadata scene.pose_distribution has no training "
                             "poses (c2ws); use --data instead")
        base = model.default_camera
        cams = [Camera(np.asarray(c), base.fx, base.fy, base.cx, base.cy, base.width, base.height)
                for c in dist["c2ws"]]
        kind, scene = model.scene.kind, model.scene
    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    shape, path = capture_path(cams, kind, scene.near, scene.far, n_frames=args.frames)
    out = _output(args)
    write_camera_path(out, path, fps=args.fps)
    print(f"wrote {len(path)} cameras ({shape}) to {out}")
    return 0


def sfm_cmd(args) -> int:
    from nerdf.train.sfm import photos_to_dataset

    report = photos_to_dataset(args.photos, args.output, camera_model=args.camera_model,
                               threads=args.threads or physical_cores(),
                               seed=args.seed, focal=args.focal,
                               log=lambda m: print(m, file=sys.stderr))
    if args.json:
        print(json.dumps(report, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    body = {"make-scene": make_scene_cmd, "info": info_cmd, "make-path": make_path_cmd,
            "sfm": sfm_cmd}[args.command]
    return run_command("nerdf-data", lambda: body(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
