"""train.held_out: the test views every scorer takes from a dataset."""

from __future__ import annotations

import numpy as np
import pytest

from nerdf.train.held_out import held_out_views


class FakeDataset:
    """The three things held_out_views reads: split, subset() and depths."""

    def __init__(self, n: int, test: list[int], depths: bool):
        self.split = {"train": [i for i in range(n) if i not in test], "test": test}
        self.cameras = [f"cam{i}" for i in range(n)]
        self.images = np.arange(n, dtype=np.float32).reshape(n, 1, 1, 1)
        self.depths = np.arange(n, dtype=np.float32).reshape(n, 1, 1) + 100 if depths else None

    def subset(self, name):
        idx = self.split[name]
        return [self.cameras[i] for i in idx], self.images[idx]


def test_keeps_the_first_views_with_images_and_depths():
    held = held_out_views(FakeDataset(6, [1, 3, 5], depths=True), "x", 2)
    assert held.cameras == ["cam1", "cam3"]
    assert held.images.ravel().tolist() == [1, 3]
    assert held.depths.ravel().tolist() == [101, 103]


def test_all_views_and_no_depths_by_default():
    held = held_out_views(FakeDataset(4, [0, 2], depths=False), "x")
    assert held.cameras == ["cam0", "cam2"] and held.depths is None


def test_no_test_views_names_the_source():
    with pytest.raises(ValueError, match="scene.json: the dataset has no test views"):
        held_out_views(FakeDataset(3, [], depths=False), "scene.json")
