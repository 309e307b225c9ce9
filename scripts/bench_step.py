#!/usr/bin/env python
"""Time one student training step (forward + VDC + backward + Adam), fp32 against bf16 autocast,
interleaved in one process so both see the same machine load. Teacher cost excluded.

    python scripts/bench_step.py [--depth 8] [--width 384] [--rays 2048] [--repeats 10]
"""

import argparse
import json
import time

import torch

from nerdf.runtime.contract import SceneInfo
from nerdf.train.distill import vdc_loss
from nerdf.train.student import Student, StudentConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--rays", type=int, default=2048)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    scene = SceneInfo(kind="ndc", near=1.0, far=10.0, background=[1.0, 1.0, 1.0],
                      ndc={"width": 504, "height": 378, "focal": 421.1, "near": 1.0})
    model = Student(StudentConfig(depth=args.depth, width=args.width), scene)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    o = torch.randn(args.rays, 3, generator=g) * 0.1
    d = torch.randn(args.rays, 3, generator=g) * 0.3
    d[:, 2] = -1
    target = torch.rand(args.rays, 3, generator=g)
    s_t = torch.rand(args.rays, 64, generator=g).sort(-1).values
    sigma_t = torch.rand(args.rays, 64, generator=g)

    def step(bf16: bool) -> float:
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(o, d, jitter=True, generator=g)
        loss = ((out["rgb"] - target) ** 2).mean()
        loss = loss + 0.1 * vdc_loss(model.density_at(out["coeffs"], s_t), sigma_t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return time.perf_counter() - t0

    times = {"fp32": [], "bf16": []}
    for i in range(args.repeats + 2):
        for mode in ("fp32", "bf16"):
            dt = step(mode == "bf16")
            if i >= 2:  # warm-up
                times[mode].append(dt)
    med = {k: sorted(v)[len(v) // 2] * 1000 for k, v in times.items()}
    print(json.dumps({"depth": args.depth, "width": args.width, "rays": args.rays,
                      "threads": torch.get_num_threads(), "fp32_ms": round(med["fp32"], 1),
                      "bf16_ms": round(med["bf16"], 1),
                      "bf16_speedup": round(med["fp32"] / med["bf16"], 2)}))


if __name__ == "__main__":
    main()
