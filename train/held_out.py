"""The held-out views a model is scored on, taken from a loaded dataset's test split.

One place picks them, so nerdf-export --data (parity on real views), the sweep and the edge
bench score the same views of the same scene. Which views the split holds is the loader's
choice (train/scene_spec.py's ``test_views`` keeps them evenly spaced); this keeps the first
``views`` of them.
"""

from __future__ import annotations

from nerdf.train.datasets import Dataset
from nerdf.train.distill import HeldOut


def held_out_views(dataset: Dataset, source: str, views: int | None = None) -> HeldOut:
    """The first ``views`` (default: all) test cameras of ``dataset``, with their images and,
    when the dataset knows them, depths.

    Raises ValueError naming ``source`` when the dataset has no test views.
    """
    cams, images = dataset.subset("test") if "test" in dataset.split else ([], None)
    if not cams:
        raise ValueError(f"{source}: the dataset has no test views to score on")
    n = len(cams) if views is None else min(len(cams), views)
    depths = (dataset.depths[dataset.split["test"]][:n] if dataset.depths is not None else None)
    return HeldOut(cams[:n], images[:n], depths)
