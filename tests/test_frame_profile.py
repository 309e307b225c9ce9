"""python -m nerdf.bench.frame_profile: a frame's kernel time split into the student's
evaluation and the frame's own work, on real onnxruntime profiles of tiny exported graphs."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from helpers.scene_infos import ndc_scene
from helpers.students import frame_student, make_student
from nerdf.bench.frame_profile import part_of, profile_frames
from nerdf.export.onnx_export import export_student


@pytest.fixture(scope="module")
def graphs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("profile")
    frame, ray = folder / "frame.onnx", folder / "ray.onnx"
    export_student(frame_student(4), frame, bench=False)
    export_student(make_student(ndc_scene()), ray, bench=False)
    return frame, ray


def test_a_frame_model_splits_into_its_student_and_its_pixels(graphs):
    result = profile_frames(graphs[0], (48, 36), threads=1, frames=2, top=5)
    parts = result["parts"]
    assert result["upsample"] == 4 and result["calls_per_frame"] >= 1
    # both parts ran: the student on the blocks' rays, the upsampler on the frame
    assert parts["student"]["nodes"] > 0 and parts["frame"]["nodes"] > 0
    assert parts["student"]["ms"] > 0 and parts["frame"]["ms"] > 0
    assert "Conv" in parts["frame"]["by_op"]                  # the upsampler's convolutions
    assert "Conv" not in parts["student"]["by_op"]
    assert parts["student"]["share"] + parts["frame"]["share"] == pytest.approx(1.0)
    assert sum(parts["student"]["by_op"].values()) == pytest.approx(parts["student"]["ms"],
                                                                    abs=0.01)
    top = [n["ms"] for n in result["top_nodes"]]
    assert len(top) == 5 and top == sorted(top, reverse=True)
    assert all(n["part"] == part_of(n["node"]) for n in result["top_nodes"])


def test_a_ray_model_is_nearly_all_student(graphs):
    result = profile_frames(graphs[1], (32, 24), threads=1, frames=1)
    assert result["upsample"] == 1
    assert result["parts"]["student"]["share"] > 0.9
    assert "Conv" not in result["parts"]["frame"]["by_op"]


def test_command_line_prints_json_and_refuses_bad_input(graphs, tmp_path):
    ok = subprocess.run([sys.executable, "-m", "nerdf.bench.frame_profile", str(graphs[0]),
                         "--frame-size", "32x24", "--frames", "1", "--threads", "1"],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["frame"] == "32x24"
    for args, message in (([str(tmp_path / "none.onnx")], "not found"),
                          ([str(graphs[0]), "--frames", "0"], "--frames"),
                          ([str(graphs[0]), "--frame-size", "big"], "--frame-size")):
        bad = subprocess.run([sys.executable, "-m", "nerdf.bench.frame_profile", *args],
                             capture_output=True, text=True, timeout=300)
        assert bad.returncode == 2, bad.stderr
        assert message in bad.stderr and "Traceback" not in bad.stderr
