"""The one way commands name their data: a scene spec is a dataset folder (or its pose file) in
any capture format, or a built-in scene (``builtin:forward`` / ``builtin:orbit``).

``load_scene`` loads either, with the training cameras' pose distribution attached to its
SceneInfo (the statistics nerdf-render's pose risk compares new poses against), and returns the
built-in scene's exact analytic teacher beside it.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from nerdf.runtime.pose_stats import pose_distribution
from nerdf.train import builtin
from nerdf.train.datasets import Dataset, load_dataset


@dataclass(frozen=True)
class BuiltinOptions:
    """How a built-in scene is generated (and cached): views, their size, the seed."""

    cache: Path = builtin.DEFAULT_CACHE
    views: int = 30
    width: int = 128
    height: int = 96
    seed: int = 0


@dataclass
class LoadedScene:
    """A loaded scene spec.

    Attributes:
        dataset: the dataset, its scene carrying the training poses' distribution.
        analytic: the exact analytic teacher of a built-in scene, else None.
        source: the spec as given.
    """

    dataset: Dataset
    analytic: object | None
    source: str


def attach_pose_distribution(dataset: Dataset) -> Dataset:
    """Record the training cameras' pose distribution in the dataset's SceneInfo (in place)."""
    cams, _ = dataset.subset("train")
    rig = "forward" if dataset.scene.kind == "ndc" else "orbit"
    dataset.scene.pose_distribution = pose_distribution(np.stack([c.c2w for c in cams]), rig)
    return dataset


def load_scene(spec: str | Path, *, factor: int | None = None, distortion: str = "undistort",
               max_views: int | None = None, test_views: int | None = None,
               n_train: int | None = None, builtin_options: BuiltinOptions = BuiltinOptions(),
               log: Callable[[str], None] | None = None) -> LoadedScene:
    """Load a scene spec (see the module docstring).

    Args:
        spec: a dataset folder / pose file, or "builtin:forward" / "builtin:orbit".
        factor, distortion, max_views: the dataset loader's options (datasets.load_dataset).
        test_views: keep this many held-out views, evenly spaced over the test split.
        n_train: keep this many training views, evenly spaced (sparse-view studies); the pose
            distribution describes the ones kept.
        builtin_options: how a built-in scene is generated.
        log: progress lines (default: stderr).
    Raises:
        ValueError (DatasetError among them) naming the spec, file or option at fault.
    """
    log = log or (lambda m: print(m, file=sys.stderr))
    source = str(spec)
    if builtin.is_builtin(source):
        o = builtin_options
        dataset, analytic = builtin.load_builtin(source, o.cache, o.views, o.width, o.height,
                                                 o.seed, log=log)
    else:
        dataset = load_dataset(spec, factor=factor, distortion=distortion, max_views=max_views,
                               log=log)
        analytic = None
    for name, wanted in (("test", test_views), ("train", n_train)):
        if wanted is None:
            continue
        if wanted < 1:
            raise ValueError(f"{source}: {name} views to keep must be >= 1, got {wanted}")
        views = list(dataset.split.get(name, []))
        if name == "train" and wanted > len(views):
            raise ValueError(f"{source}: only {len(views)} training views exist, {wanted} asked")
        if len(views) > wanted:
            keep = np.linspace(0, len(views) - 1, wanted).round().astype(int)
            dataset = dataclasses.replace(dataset, split={**dataset.split,
                                                          name: [views[i] for i in keep]})
    return LoadedScene(attach_pose_distribution(dataset), analytic, source)
