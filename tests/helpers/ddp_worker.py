"""Run by tests/test_training.py under torchrun: distil for a few steps on 2 CPU ranks, then
compare this rank's replica with rank 0's (broadcast) and write a report per rank."""

import hashlib
import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from helpers.builtin_scenes import TINY  # noqa: E402
from nerdf.train.batches import BankedBatches  # noqa: E402
from nerdf.train.builtin import load_builtin  # noqa: E402
from nerdf.train.distill import DistillConfig, HeldOut, distill  # noqa: E402
from nerdf.train.distributed import init_distributed  # noqa: E402
from nerdf.train.student import StudentConfig  # noqa: E402


def main(cache: str, out_dir: str) -> None:
    d = init_distributed()
    dataset, teacher = load_builtin("builtin:forward", Path(cache), TINY["n_views"], TINY["width"],
                                    TINY["height"], TINY["seed"], log=lambda m: None)
    cams, _ = dataset.subset("train")
    test_cams, test_images = dataset.subset("test")
    cfg = DistillConfig(steps=6, batch_rays=256, eval_every=0, checkpoint_every=0)
    config = StudentConfig(depth=2, width=32, n_fourier=4, n_points=4, n_samples=16)
    _, student = distill(teacher, cams, HeldOut(test_cams[:1], test_images[:1]), dataset.scene,
                         config, cfg, Path(out_dir) / "ddp.pt", dist=d)
    mine = torch.cat([p.detach().flatten() for p in student.parameters()])
    reference = mine.clone()
    dist.broadcast(reference, src=0)
    first_pose = BankedBatches(teacher, cams, "forward", cfg, d.rank).stream.chunk(0).rays_o[0].tolist()
    report = {"rank": d.rank, "first_pose": first_pose,
              "checksum": hashlib.sha256(mine.numpy().tobytes()).hexdigest(),
              "max_abs_diff": float((mine - reference).abs().max())}
    (Path(out_dir) / f"rank{d.rank}.json").write_text(json.dumps(report))
    dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
