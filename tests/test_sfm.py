"""Structure from motion (issue 13, item 2): photos rendered from a built-in scene, whose true
poses are known, are posed by pycolmap and written as an LLFF dataset the loaders read."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("pycolmap")

from nerdf.runtime.capture_files import read_llff  # noqa: E402
from nerdf.train.datasets import load_dataset  # noqa: E402
from nerdf.train.sfm import SfmError, photos_to_dataset, pose_error  # noqa: E402

# Slow lane: the SfM fixture alone took 120 s on the 2-core machine.
pytestmark = pytest.mark.slow

# Stated tolerances after the similarity alignment. COLMAP is not bit-deterministic across thread
# schedules: on 2 threads the focal landed 0.05-6.4% off over runs (a forward rig's small baseline
# leaves it loosely determined), and a 6.1% run failed CI. The tests therefore pose on one thread,
# where a fixed seed gives the same reconstruction every run (3.5% focal error on this scene,
# checked below), so the bounds judge one reproducible result, not the luck of a schedule.
MAX_ROTATION_DEG = 1.0
MAX_CENTRE_REL = 0.15     # of the rig's size (mean distance of its centres from their centroid)
MAX_FOCAL_REL = 0.06


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from nerdf.train.scenes import make_scene

    root = tmp_path_factory.mktemp("sfm") / "scene"
    make_scene(root, rig="forward", n_views=20, width=256, height=192, seed=0)
    return root


def _true_and_estimated(scene: Path, dataset: Path) -> tuple[np.ndarray, np.ndarray]:
    truth = read_llff(scene / "poses_bounds.npy")
    names = sorted(p.name for p in (scene / "images").iterdir())
    got = read_llff(dataset / "poses_bounds.npy")
    est_names = sorted(p.name for p in (dataset / "images").iterdir())
    true = np.stack([truth.views[names.index(n)].c2w for n in est_names])
    return true, np.stack([v.c2w for v in got.views])


@pytest.mark.slow
def test_sfm_recovers_the_true_poses(scene, tmp_path):
    report = photos_to_dataset(scene / "images", tmp_path / "ds", camera_model="SIMPLE_PINHOLE",
                               threads=1, log=lambda m: None)
    assert report["registered"] == report["photos"] == 20
    true, est = _true_and_estimated(scene, tmp_path / "ds")
    err = pose_error(est, true)
    assert err["rotation_deg_median"] < MAX_ROTATION_DEG, err
    assert err["centre_rel_median"] < MAX_CENTRE_REL, err
    f_true = read_llff(scene / "poses_bounds.npy").views[0].focal[0]
    assert abs(report["focal"][0] - f_true) / f_true < MAX_FOCAL_REL
    assert json.loads((tmp_path / "ds" / "sfm.json").read_text()) == report
    # The loaders read what it wrote: forward-facing, so NDC, at the photos' size.
    d = load_dataset(tmp_path / "ds")
    assert d.format == "llff" and d.scene.kind == "ndc" and (d.width, d.height) == (256, 192)


@pytest.mark.slow
def test_sfm_on_one_thread_is_reproducible(scene, tmp_path):
    """The premise of the bounds above: one thread and one seed give the same poses twice."""
    runs = []
    for name in ("a", "b"):
        photos_to_dataset(scene / "images", tmp_path / name, camera_model="SIMPLE_PINHOLE",
                          threads=1, seed=3, log=lambda m: None)
        runs.append(np.load(tmp_path / name / "poses_bounds.npy"))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.slow
def test_sfm_with_a_radial_lens_undistorts_through_colmap(scene, tmp_path):
    report = photos_to_dataset(scene / "images", tmp_path / "ds", threads=1, log=lambda m: None)
    assert report["camera_model"] == "SIMPLE_RADIAL" and "undistort_s" in report["seconds"]
    assert report["registered"] >= 16
    true, est = _true_and_estimated(scene, tmp_path / "ds")
    assert pose_error(est, true)["rotation_deg_median"] < MAX_ROTATION_DEG
    load_dataset(tmp_path / "ds")


def test_pose_error_is_zero_for_a_similar_copy():
    from helpers.poses import forward_facing_poses, rotation

    true = forward_facing_poses(8, np.random.default_rng(0))
    R, s, t = rotation([0.3, 1.0, -0.2], 1.1), 3.7, np.array([1.0, -2.0, 0.5])
    est = true.copy()
    est[:, :3, :3] = R.T @ true[:, :3, :3]
    est[:, :3, 3] = (true[:, :3, 3] - t) @ R / s
    err = pose_error(est, true)
    assert err["rotation_deg_max"] < 1e-5 and err["centre_rel_max"] < 1e-9
    assert err["scale"] == pytest.approx(s)
    est[3, :3, 3] += 0.5  # one camera off: the centre error shows it
    assert pose_error(est, true)["centre_rel_max"] > 0.1


def test_sfm_bad_input(tmp_path, scene):
    (tmp_path / "two").mkdir()
    for p in sorted((scene / "images").iterdir())[:2]:
        shutil.copy(p, tmp_path / "two" / p.name)
    with pytest.raises(SfmError, match=r"two: needs at least 3 photos"):
        photos_to_dataset(tmp_path / "two", tmp_path / "out")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    with pytest.raises(SfmError, match=r"full: output folder exists and is not empty"):
        photos_to_dataset(scene / "images", tmp_path / "full")
    with pytest.raises(SfmError, match="camera model"):
        photos_to_dataset(scene / "images", tmp_path / "o", camera_model="FISHEYE9")
    r = subprocess.run([sys.executable, "-m", "nerdf.train.cli_data", "sfm", str(tmp_path / "two"),
                        "-o", str(tmp_path / "out")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "needs at least 3" in r.stderr
    assert not (tmp_path / "out").exists()
