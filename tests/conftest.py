"""Shared fixtures: tiny built-in scenes generated once per test session."""

import os
from pathlib import Path

# One intra-op thread per test process: the suite's figures are not timings, and on a loaded
# 2-core machine two threads per process can run an order of magnitude slower.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

TINY = {"n_views": 10, "width": 32, "height": 24, "seed": 0, "n_samples": 256}


@pytest.fixture(scope="session")
def scene_cache(tmp_path_factory) -> Path:
    """A cache folder holding the tiny built-in scenes (the layout train.builtin expects)."""
    from nerdf.train import builtin, scenes

    cache = tmp_path_factory.mktemp("scenes")
    for rig in ("forward", "orbit"):
        folder = builtin.builtin_dir(cache, rig, TINY["n_views"], TINY["width"], TINY["height"],
                                     TINY["seed"])
        scenes.make_scene(folder, rig=rig, n_views=TINY["n_views"], width=TINY["width"],
                          height=TINY["height"], seed=TINY["seed"], n_samples=TINY["n_samples"])
    return cache


@pytest.fixture(scope="session")
def tiny_forward(scene_cache):
    """(dataset, analytic teacher) of the tiny forward-facing built-in scene."""
    from nerdf.train.builtin import load_builtin

    return load_builtin("builtin:forward", scene_cache, TINY["n_views"], TINY["width"],
                        TINY["height"], TINY["seed"], log=lambda m: None)
