"""Seed study of distillation stability: does the loss stay finite for every seed, and are the
gradient clip and the learning-rate warm-up needed?

    python -m nerdf.bench.seed_study -o runs/seed_study.json [--seeds 5] [--steps 300]

Distils NeRDF students from the exact analytic teacher of the built-in scenes (forward and orbit,
small views) for every seed under four training set-ups: the defaults (warm-up 100 steps, gradient
norm clipped at 1.0), neither, and both again at 10x the learning rate. Each run reports whether it
finished (a non-finite loss stops distillation with TrainingError), its held-out PSNR, the largest
gradient norm seen and how many steps the clip acted on. Prints a table; writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nerdf.bench.tables import markdown_table
from nerdf.runtime.cli_common import add_output, add_threads
from nerdf.runtime.cpu import physical_cores
from nerdf.runtime.files import write_text_atomic

SETUPS = {
    "default (warm-up 100, clip 1.0)": {},
    "no warm-up, no clip": {"warmup_steps": 0, "grad_clip": 0.0},
    "lr x10, warm-up + clip": {"lr": 5e-3, "lr_final": 5e-4},
    "lr x10, no warm-up, no clip": {"lr": 5e-3, "lr_final": 5e-4, "warmup_steps": 0,
                                    "grad_clip": 0.0},
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_output(p, "the study's JSON file", required=True)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--cache", type=Path, default=Path("runs") / "scenes")
    add_threads(p, "torch threads")
    args = p.parse_args(argv)

    import torch

    from nerdf.train import builtin
    from nerdf.train.distill import DistillConfig, HeldOut, TrainingError, distill
    from nerdf.train.scene_spec import attach_pose_distribution
    from nerdf.train.student import StudentConfig

    torch.set_num_threads(args.threads or physical_cores())
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rig in ("forward", "orbit"):
            dataset, teacher = builtin.load_builtin(f"builtin:{rig}", args.cache, 20, 48, 36, 0,
                                                    log=lambda m: print(m, file=sys.stderr))
            dataset = attach_pose_distribution(dataset)
            train_cams, _ = dataset.subset("train")
            held = HeldOut(*dataset.subset("test"))
            for name, overrides in SETUPS.items():
                for seed in range(args.seeds):
                    cfg = DistillConfig(steps=args.steps, batch_rays=args.batch, eval_every=0,
                                        checkpoint_every=0, seed=seed, **overrides)
                    t0 = time.monotonic()
                    row = {"scene": rig, "setup": name, "seed": seed}
                    try:
                        m, _ = distill(teacher, train_cams, held, dataset.scene,
                                       StudentConfig(depth=4, width=128, n_fourier=8), cfg,
                                       Path(tmp) / "s.pt")
                        row.update(status="ok", psnr=m["held_out"]["psnr"],
                                   grad_norm_max=m["grad_norm_max"],
                                   clipped_steps=m["clipped_steps"],
                                   nonfinite_grad_steps=m["nonfinite_grad_steps"])
                    except TrainingError as err:
                        row.update(status=f"non-finite: {err}".split(";")[0])
                    row["seconds"] = round(time.monotonic() - t0, 1)
                    rows.append(row)
                    print(f"{rig:8s} {name:32s} seed {seed}: {row['status']:10s} "
                          f"{row.get('psnr', float('nan')):6.2f} dB  grad max "
                          f"{row.get('grad_norm_max', float('nan')):8.3g}  clipped "
                          f"{row.get('clipped_steps', '-')}", file=sys.stderr, flush=True)

    summary, table = [], []
    for rig in ("forward", "orbit"):
        for name in SETUPS:
            mine = [r for r in rows if r["scene"] == rig and r["setup"] == name]
            ok = [r for r in mine if r["status"] == "ok" and math.isfinite(r["psnr"])]
            ps = [r["psnr"] for r in ok]
            entry = {"scene": rig, "setup": name, "runs": len(mine), "finished": len(ok),
                     "psnr_mean": float(np.mean(ps)) if ps else None,
                     "psnr_std": float(np.std(ps)) if ps else None,
                     "grad_norm_max": max((r["grad_norm_max"] for r in ok), default=None),
                     "clipped_steps_mean": float(np.mean([r["clipped_steps"] for r in ok]))
                     if ok else None}
            summary.append(entry)
            psnr = (f"{entry['psnr_mean']:.2f} ± {entry['psnr_std']:.2f}" if ps else "-")
            gmax = f"{entry['grad_norm_max']:.3g}" if ok else "-"
            clip = f"{entry['clipped_steps_mean']:.0f} / {args.steps}" if ok else "-"
            table.append([rig, name, f"{len(ok)}/{len(mine)}", psnr, gmax, clip])
    print("\n".join(markdown_table(["scene", "set-up", "finished", "PSNR dB (mean ± std)",
                                    "largest grad norm", "steps clipped"], table)))
    command = " ".join(["python", "-m nerdf.bench.seed_study", *(argv or sys.argv[1:])])
    write_text_atomic(args.output, json.dumps({"command": command, "steps": args.steps,
                                               "batch": args.batch, "rows": rows,
                                               "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
