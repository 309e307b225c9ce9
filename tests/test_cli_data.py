"""nerdf-data: make-scene, info and make-path through the real command line."""

import json
import subprocess
import sys

import pytest

from helpers.builtin_scenes import TINY
from nerdf.runtime.poses import load_poses
from nerdf.train import builtin
from nerdf.train.cli_data import main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "nerdf.train.cli_data", *args],
                          capture_output=True, text=True, timeout=300)


def test_make_scene_then_info_json(tmp_path):
    out = tmp_path / "scene"
    r = run_cli("make-scene", str(out), "--rig", "forward", "--views", "4", "--scene-size", "16x12",
                "--samples", "128", "--json")
    assert r.returncode == 0, r.stderr
    made = json.loads(r.stdout)[0]
    assert made["n_views"] == 4 and made["width"] == 16
    r = run_cli("info", str(out), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    for key in ("format", "n_train", "n_test", "width", "height", "near", "far", "ndc"):
        assert key in info
    assert info["format"] == "llff" and info["ndc"] is True and info["n_train"] + info["n_test"] == 4


@pytest.mark.parametrize("rig", ["forward", "orbit"])
def test_make_path_from_dataset_parses_back(scene_cache, tmp_path, rig):
    folder = builtin.builtin_dir(scene_cache, rig, TINY["n_views"], TINY["width"], TINY["height"],
                                 TINY["seed"])
    path = tmp_path / "camera_path.json"
    assert main(["make-path", str(path), "--data", str(folder), "--frames", "12"]) == 0
    cams = load_poses(path)
    assert len(cams) == 12
    assert cams[0].width == TINY["width"] and cams[0].height == TINY["height"]


def test_bad_input_exits_2_with_one_line(tmp_path):
    r = run_cli("info", str(tmp_path / "missing"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("make-scene", str(tmp_path / "x"), "--scene-size", "big")
    assert r.returncode == 2 and "--scene-size" in r.stderr
    r = run_cli("make-scene", str(tmp_path / "x"), "--size", "16x12")
    assert r.returncode == 2 and "--size is now --scene-size" in r.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "transforms_train.json").write_text("{not json")
    r = run_cli("info", str(tmp_path / "bad"))
    assert r.returncode == 2 and "transforms_train.json" in r.stderr


def test_output_as_option_or_positional(tmp_path):
    r = run_cli("make-scene", "-o", str(tmp_path / "a"), "--rig", "forward", "--views", "3",
                "--scene-size", "8x6", "--samples", "16")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "a" / "poses_bounds.npy").is_file()
    r = run_cli("make-path", "--output", str(tmp_path / "p.json"), "--data", str(tmp_path / "a"),
                "--frames", "4")
    assert r.returncode == 0, r.stderr
    assert len(load_poses(tmp_path / "p.json")) == 4
    r = run_cli("make-path", str(tmp_path / "q.json"), "-o", str(tmp_path / "r.json"), "--data",
                str(tmp_path / "a"))
    assert r.returncode == 2 and "give the output once" in r.stderr
    r = run_cli("make-path", "--data", str(tmp_path / "a"))
    assert r.returncode == 2 and "-o/--output" in r.stderr
