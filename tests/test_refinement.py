"""A frame model's frame refined by its per-ray student (runtime/refinement.py, nerdf-render
--refine-with): which pixels are chosen, that they come from the per-ray model and the rest from
the frame model, the refusals, and the command line. Real exported graphs of a tiny scene."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from helpers.pose_documents import pose_file
from helpers.scene_infos import bounded_scene, ndc_scene
from helpers.students import SMALL, frame_student
from nerdf.export.onnx_export import export_student
from nerdf.runtime.cli_render import main as render_main
from nerdf.runtime.model import NerdfModel
from nerdf.runtime.refinement import FrameRefiner, refined_pixels, refinement_scores
from nerdf.train.student import Student, StudentConfig


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """(frame model x2, its per-ray student, a per-ray student of another scene), exported."""
    folder = tmp_path_factory.mktemp("refine")
    frame = frame_student(2)
    ray = Student(StudentConfig(**SMALL), ndc_scene()).eval()
    ray.load_state_dict({k: v for k, v in frame.state_dict().items()
                         if not k.startswith("upsampler.")})
    torch.manual_seed(3)
    other = Student(StudentConfig(**SMALL), bounded_scene()).eval()
    paths = [folder / "frame.onnx", folder / "ray.onnx", folder / "other.onnx"]
    for student, path in zip((frame, ray, other), paths):
        export_student(student, path, bench=False)
    return paths


class TestSelection:
    """The pixels chosen: the given share, the largest local colour gradients."""

    def test_flat_colour_scores_zero(self):
        assert float(refinement_scores(np.full((6, 8, 3), 0.4)).max()) == 0.0

    def test_an_edge_and_its_neighbours_score_highest(self):
        rgb = np.zeros((10, 12, 3))
        rgb[:, 6:] = 1.0                                  # a vertical edge between x = 5 and 6
        scores = refinement_scores(rgb)
        assert scores.shape == (10, 12)
        # the forward difference sits at x = 5; the 3x3 maximum widens it to both sides
        assert (scores[:, 4:7] == 3.0).all()
        assert (scores[:, :4] == 0).all() and (scores[:, 7:] == 0).all()

    @pytest.mark.parametrize("fraction", [0.01, 0.1, 0.25, 1.0])
    def test_count_and_order(self, fraction):
        scores = np.random.default_rng(0).random((17, 23))
        idx = refined_pixels(scores, fraction)
        assert idx.size == math.ceil(fraction * scores.size)
        assert len(set(idx.tolist())) == idx.size and (np.diff(idx) > 0).all()
        left = np.setdiff1d(np.arange(scores.size), idx)
        if left.size:
            assert scores.reshape(-1)[idx].min() >= scores.reshape(-1)[left].max()

    def test_bad_colour_shape_refused(self):
        with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
            refinement_scores(np.zeros((4, 4)))


class TestRefiner:
    """Chosen pixels from the per-ray model, the others from the frame model, one frame."""

    def test_every_pixel_refined_is_the_per_ray_render(self, models):
        frame, ray = NerdfModel.open(models[0]), NerdfModel.open(models[1])
        cam = frame.default_camera.resized(20, 14)
        out = FrameRefiner(frame, ray, 1.0).render_camera(cam)
        ref = ray.render_camera(cam)
        for key in ("rgb", "depth", "opacity"):
            np.testing.assert_allclose(out[key], ref[key], atol=1e-6)

    def test_a_share_refined_the_rest_upsampled(self, models):
        frame, ray = NerdfModel.open(models[0]), NerdfModel.open(models[1])
        cam = frame.default_camera.resized(24, 18)
        base, full = frame.render_camera(cam), ray.render_camera(cam)
        out = FrameRefiner(frame, ray, 0.2).render_camera(cam)
        chosen = np.zeros(24 * 18, bool)
        chosen[refined_pixels(refinement_scores(base["rgb"]), 0.2)] = True
        chosen = chosen.reshape(18, 24)
        assert chosen.sum() == math.ceil(0.2 * 24 * 18)
        for key in ("rgb", "depth", "opacity"):
            np.testing.assert_allclose(out[key][chosen], full[key][chosen], atol=1e-6)
            np.testing.assert_array_equal(out[key][~chosen], base[key][~chosen])
        assert out["rgb"].shape == (18, 24, 3) and out["depth"].shape == (18, 24)

    def test_refusals_name_the_cause(self, models):
        frame, ray, other = (NerdfModel.open(p) for p in models)
        with pytest.raises(ValueError, match="not a frame model"):
            FrameRefiner(ray, ray)
        with pytest.raises(ValueError, match="single rays"):
            FrameRefiner(frame, frame)
        with pytest.raises(ValueError, match="different scenes"):
            FrameRefiner(frame, other)
        for bad in (0.0, -0.1, 1.5):
            with pytest.raises(ValueError, match="fraction"):
                FrameRefiner(frame, ray, bad)


class TestCommandLine:
    """nerdf-render -m FRAME --refine-with RAY writes the refined frames and says so."""

    def test_frames_and_summary(self, models, tmp_path, capsys):
        out = tmp_path / "frames"
        code = render_main([str(pose_file(tmp_path, n=2)), "-m", str(models[0]), "--refine-with",
                            str(models[1]), "--refine-fraction", "0.3", "-o", str(out),
                            "--json", "--quiet", "--width", "24", "--height", "18"])
        captured = capsys.readouterr()
        assert code == 0, captured.err
        summary = json.loads(captured.out)
        assert summary["refine"] == {"model": "ray.onnx", "fraction": 0.3}
        assert sorted(p.name for p in out.iterdir()) == ["frame_00000.png", "frame_00001.png"]

    @pytest.mark.parametrize("flags,named", [
        (["--refine-fraction", "0.2"], "--refine-with"),
        (["--refine-with", "RAY", "--reuse"], "--reuse"),
        (["--refine-with", "RAY", "--refine-fraction", "2"], "fraction"),
        (["--refine-with", "FRAME"], "single rays"),
    ])
    def test_bad_combinations_exit_2_and_write_nothing(self, models, tmp_path, capsys, flags,
                                                       named):
        flags = [{"RAY": str(models[1]), "FRAME": str(models[0])}.get(f, f) for f in flags]
        out = tmp_path / "o"
        code = render_main([str(pose_file(tmp_path, n=1)), "-m", str(models[0]), "-o", str(out),
                            "--quiet", *flags])
        err = capsys.readouterr().err
        assert code == 2 and named in err and "Traceback" not in err
        assert not out.exists()
