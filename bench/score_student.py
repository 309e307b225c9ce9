#!/usr/bin/env python
"""Score a student checkpoint on a dataset's held-out views (PSNR, SSIM, depth error).

    python -m nerdf.bench.score_student student.pt DATA_FOLDER [--json]
"""

import argparse
import json

from nerdf.train.datasets import load_dataset
from nerdf.train.distill import load_student
from nerdf.train.evaluation import evaluate_views


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("data")
    args = p.parse_args()
    student, ckpt = load_student(args.checkpoint)
    dataset = load_dataset(args.data)
    cams, images = dataset.subset("test")
    depths = None
    if dataset.depths is not None and student.config.head == "fourier":
        depths = dataset.depths[dataset.split["test"]]
    result = evaluate_views(lambda o, d: student(o, d), cams, images, depths)
    result.pop("per_view")
    print(json.dumps({"checkpoint": args.checkpoint, "step": ckpt["step"], **result}))


if __name__ == "__main__":
    main()
