#!/usr/bin/env python
"""How many slabs hold a pixel's light, and how much of it its block's K slabs hold.

    python -m nerdf.bench.slab_light STUDENT.pt DATA [--view 0] [--factor 4] [--threads 1]

For a student trained with ``--vm-colour slabs`` (a forward-facing capture): renders one
held-out view at full resolution and at the frame model's block rays, and prints as JSON the
number of slabs a pixel needs for 90 / 95 / 99% of its light (median, mean, 90th percentile),
and, for K = 1, 2, 4, 8, the share of a pixel's light in its block's K slabs of largest weight
against the share in its own K (what ``nerdf-train upsampler --shading-slabs K`` reads).
"""

from __future__ import annotations

import argparse
import json

import torch

from nerdf.runtime.cameras import camera_rays
from nerdf.runtime.cli_common import add_threads
from nerdf.runtime.upsampling import frame_rays
from nerdf.train.distill import load_student
from nerdf.train.scene_spec import load_scene


def _weights(student, o, d, chunk: int = 32768) -> torch.Tensor:
    parts = [student(torch.from_numpy(o[i:i + chunk]), torch.from_numpy(d[i:i + chunk]))
             ["slab_weights"] for i in range(0, len(o), chunk)]
    return torch.cat(parts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("student", help="student checkpoint trained with --vm-colour slabs")
    p.add_argument("data", help="the capture it was trained on")
    p.add_argument("--view", type=int, default=0, help="held-out view (default 0)")
    p.add_argument("--factor", type=int, default=4, help="block size f (default 4)")
    add_threads(p, "torch threads")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    student, _ = load_student(args.student)
    if not student.has_slab_colour():
        raise SystemExit(f"{args.student}: not a slab-colour student (--vm-colour slabs)")
    cams, _ = load_scene(args.data, factor=None, distortion="undistort").dataset.subset("test")
    cam = cams[args.view]
    with torch.inference_mode():
        own = _weights(student, *camera_rays(cam)).reshape(cam.height, cam.width, -1)
        lo, ld = frame_rays(cam, args.factor)
        block = _weights(student, lo.reshape(-1, 3), ld.reshape(-1, 3))
    total = own.sum(-1).clamp_min(1e-6)
    ranked = torch.sort(own, -1, descending=True).values.cumsum(-1) / total[..., None]
    out = {"view": args.view, "factor": args.factor, "slabs_for_share": {}, "block_share": {}}
    for q in (0.9, 0.95, 0.99):
        need = ((ranked < q).sum(-1) + 1).float()
        out["slabs_for_share"][f"{q:g}"] = {"median": float(need.median()),
                                            "mean": float(need.mean()),
                                            "p90": float(need.quantile(0.9))}
    h, w = lo.shape[:2]
    f = args.factor
    for k in (1, 2, 4, 8):
        top = torch.topk(block, k, -1).indices.reshape(h, w, k)
        up = top.repeat_interleave(f, 0).repeat_interleave(f, 1)[:cam.height, :cam.width]
        held = torch.gather(own, -1, up).sum(-1) / total
        best = torch.topk(own, k, -1).values.sum(-1) / total
        out["block_share"][str(k)] = {"block": float(held.mean()), "own": float(best.mean())}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
