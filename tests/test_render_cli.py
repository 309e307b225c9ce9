"""nerdf-render (runtime/cli_render.py) and runtime/images.py: frames on disk, EXR channels, depth
PNGs, --info, --json, pose-risk warnings, bad poses (exit 2, nothing written), torch-free import."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers.pose_documents import pose_file
from nerdf.runtime import images
from nerdf.runtime.cli_render import main as render_main
from nerdf.runtime.pose_stats import RISK_3DB

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    """A tiny exported NDC student with a default camera (32x24) and training-pose statistics."""
    from helpers.students import export_ndc_model

    return export_ndc_model(tmp_path_factory.mktemp("model"))


class TestFramesOnDisk:
    """Frames land on disk as PNG or EXR, match the model, with a JSON summary."""

    def test_png_frames_and_json_summary(self, model_path, tmp_path, capsys):
        out = tmp_path / "frames"
        code = render_main([str(pose_file(tmp_path)), "-m", str(model_path), "-o", str(out), "--json",
                            "--quiet", "--depth"])
        captured = capsys.readouterr()
        assert code == 0, captured.err
        summary = json.loads(captured.out)
        assert {"frames", "mean_fps", "provider", "outputs", "max_pose_risk"} <= set(summary)
        assert summary["frames"] == 3 and summary["provider"] == "cpu" and summary["mean_fps"] > 0
        assert summary["max_pose_risk"] is not None and summary["max_pose_risk"] < 10
        names = sorted(p.name for p in out.iterdir())
        assert names == ["depth_00000.png", "depth_00001.png", "depth_00002.png",
                         "frame_00000.png", "frame_00001.png", "frame_00002.png"]
        assert summary["outputs"] == [str(out / f"frame_{k:05d}.png") for k in range(3)]
        img = images.read_image(out / "frame_00000.png")
        assert img.shape == (24, 32, 3) and img.std() > 0
        assert images.read_image(out / "depth_00001.png").shape == (24, 32, 3)

    def test_frames_match_the_model(self, model_path, tmp_path):
        from nerdf.runtime.model import NerdfModel
        from nerdf.runtime.poses import load_poses

        out = tmp_path / "f"
        poses = pose_file(tmp_path, n=1)
        assert render_main([str(poses), "-m", str(model_path), "-o", str(out), "--quiet",
                            "--format", "exr"]) == 0
        model = NerdfModel.open(model_path)
        cam = load_poses(poses, default_camera=model.scene.default_camera)[0]
        ref = model.render_camera(cam)
        exr = images.read_image(out / "frame_00000.exr")
        assert images.channel_names(out / "frame_00000.exr") == ["R", "G", "B", "A", "Z"]
        np.testing.assert_allclose(exr[..., :3], ref["rgb"], atol=1e-6)
        np.testing.assert_allclose(exr[..., 3], ref["opacity"], atol=1e-6)
        np.testing.assert_allclose(exr[..., 4], ref["depth"], rtol=1e-6)


class TestFrameSize:
    """Frames come at the training resolution unless flags or the camera ask otherwise."""

    def test_size_override_threads_chunk(self, model_path, tmp_path, capsys):
        out = tmp_path / "o"
        assert render_main([str(pose_file(tmp_path, n=1)), "-m", str(model_path), "-o", str(out),
                            "--width", "16", "--height", "12", "--threads", "1", "--chunk", "50",
                            "--json", "--quiet"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert (summary["width"], summary["height"]) == (16, 12)
        assert images.read_image(out / "frame_00000.png").shape == (12, 16, 3)

    def test_capture_sizes_render_at_the_training_resolution(self, model_path, tmp_path, capsys):
        # poses_bounds.npy's hwf is the capture's photo size (here 4x the model's 32x24): without
        # --width/--height the frames come out at the training resolution, with one stderr line.
        rows = np.zeros((2, 17))
        for k in range(2):
            m = np.zeros((3, 5))
            m[:, 0], m[:, 1], m[:, 2] = [0, -1, 0], [1, 0, 0], [0, 0, 1]   # [down, right, back]
            m[:, 3] = [0.03 * k, 0.0, 0.0]
            m[:, 4] = [96, 128, 4 * 30.0]                                  # h, w, focal
            rows[k, :15], rows[k, 15:] = m.reshape(-1), [1.0, 10.0]
        llff = tmp_path / "poses_bounds.npy"
        np.save(llff, rows)
        out = tmp_path / "llff"
        assert render_main([str(llff), "-m", str(model_path), "-o", str(out), "--json"]) == 0
        captured = capsys.readouterr()
        summary = json.loads(captured.out)
        assert (summary["width"], summary["height"]) == (32, 24)
        assert images.read_image(out / "frame_00001.png").shape == (24, 32, 3)
        assert "32x24, the model's training resolution" in captured.err and "128x96" in captured.err
        # --width/--height still choose; a camera JSON's own size is a request and is kept.
        assert render_main([str(llff), "-m", str(model_path), "-o", str(tmp_path / "w"), "--json",
                            "--quiet", "--height", "48"]) == 0
        assert json.loads(capsys.readouterr().out)["width"] == 64
        asked = pose_file(tmp_path, n=1, name="asked.json", width=40, height=30)
        assert render_main([str(asked), "-m", str(model_path), "-o", str(tmp_path / "a"), "--json",
                            "--quiet"]) == 0
        assert json.loads(capsys.readouterr().out)["width"] == 40


class TestInfo:
    """--info describes the model without any pose."""

    def test_info_needs_no_pose(self, model_path, capsys):
        assert render_main(["--info", "-m", str(model_path)]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["head"] == "fourier" and info["scene"]["kind"] == "ndc"
        assert info["nerdf_format_version"] == 1 and info["file"] == "scene.onnx"


class TestPoseRiskWarning:
    """A pose far from the training poses warns and reports its risk."""

    def test_far_pose_warns(self, model_path, tmp_path, capsys):
        out = tmp_path / "w"
        assert render_main([str(pose_file(tmp_path, n=2, offset=5.0)), "-m", str(model_path), "-o",
                            str(out), "--json", "--quiet"]) == 0
        captured = capsys.readouterr()
        assert "warning" in captured.err and "outside the training poses" in captured.err
        summary = json.loads(captured.out)
        assert summary["max_pose_risk"] > 1 and summary["max_pose_risk"] == max(summary["pose_risks"])
        assert summary["pose_risk_level"] in ("outside", "far")
        assert summary["pose_risk_3db"] == RISK_3DB
        if summary["max_pose_risk"] >= RISK_3DB:
            assert "lost 3 dB" in captured.err


class TestBadInputExits2:
    """Bad poses, models, providers and arguments exit 2 with one line, writing nothing."""

    @pytest.mark.parametrize("bad, field", [
        ({"camera_to_world": [[1, 0, 0], [0, 1, 0]]}, "camera_to_world"),
        ({"camera_to_world": np.eye(4).tolist(), "fx": -3}, "fx"),
        ({"camera_to_world": np.diag([2.0, 1.0, 1.0, 1.0]).tolist()}, "orthonormal"),
    ])
    def test_bad_pose_exits_2_and_writes_nothing(self, model_path, tmp_path, capsys, bad, field):
        good = {"camera_to_world": np.eye(4).tolist()}
        poses = tmp_path / "bad.json"
        poses.write_text(json.dumps({"cameras": [good, good, bad]}))
        out = tmp_path / "out"
        out.mkdir()
        code = render_main([str(poses), "-m", str(model_path), "-o", str(out)])
        err = capsys.readouterr().err
        assert code == 2
        assert "bad.json" in err and "frame 2" in err and field in err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert list(out.iterdir()) == []

    def test_bad_model_and_provider_and_arguments(self, model_path, tmp_path, capsys):
        poses = str(pose_file(tmp_path, n=1))
        junk = tmp_path / "junk.onnx"
        junk.write_text("nope")
        assert render_main([poses, "-m", str(junk), "-o", str(tmp_path / "a")]) == 2
        assert "junk.onnx" in capsys.readouterr().err
        import onnxruntime as ort
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            assert render_main([poses, "-m", str(model_path), "-o", str(tmp_path / "b"),
                                "--provider", "cuda"]) == 2
            assert "cuda" in capsys.readouterr().err
        assert render_main(["-m", str(model_path), "-o", str(tmp_path / "c")]) == 2  # no POSE
        assert render_main([poses, "-m", str(model_path), "--provider", "gpu9"]) == 2
        assert render_main([poses, "-m", str(model_path), "-o", str(tmp_path / "d"),
                            "--width", "0"]) == 2
        missing = render_main([str(tmp_path / "none.json"), "-m", str(model_path), "-o",
                               str(tmp_path / "e")])
        assert missing == 2 and "none.json" in capsys.readouterr().err
        for name in "abcde":
            assert not (tmp_path / name).exists()


class TestTorchFreeEntryPoint:
    """The module entry point renders without importing torch or training code."""

    def test_subprocess_module_entry_point_is_torch_free(self, model_path, tmp_path):
        out = tmp_path / "sub"
        poses = pose_file(tmp_path, n=2)
        script = ("import sys, runpy; sys.argv = ['nerdf-render'] + sys.argv[1:]\n"
                  "try:\n    runpy.run_module('nerdf.runtime.cli_render', run_name='__main__')\n"
                  "except SystemExit as e:\n"
                  "    bad = {'torch', 'kornia', 'nerdf.train', 'nerdf.export'} & set(sys.modules)\n"
                  "    assert not bad, bad\n    raise\n")
        env = {**os.environ, "PYTHONPATH": str(ROOT / "tests")}
        proc = subprocess.run([sys.executable, "-c", script, str(poses), "-m", str(model_path), "-o",
                               str(out), "--json"], capture_output=True, text=True, timeout=120,
                              env=env)
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["frames"] == 2
        proc = subprocess.run([sys.executable, "-m", "nerdf.runtime.cli_render", str(poses), "-m",
                               str(model_path), "-o", str(out), "--format", "exr", "--quiet"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert sorted(p.name for p in out.iterdir()) == [
            "frame_00000.exr", "frame_00000.png", "frame_00001.exr", "frame_00001.png"]
        assert images.read_image(out / "frame_00001.exr").shape == (24, 32, 5)


# --------------------------------------------------------------------------- images


class TestPng:
    """PNGs round to the nearest level, write atomically, create folders, refuse bad shapes."""

    def test_png_rounding_and_atomic_write(self, tmp_path):
        rgb = np.array([[[0.0, 0.5, 1.0], [1.0 / 255 * 0.49, 1.0 / 255 * 0.51, 2.0]],
                        [[-1.0, np.nan, 0.25], [0.999, 0.002, 0.0]]], np.float32)
        path = images.write_png(tmp_path / "a.png", rgb)
        got = np.round(images.read_image(path) * 255).astype(int)
        assert got.tolist() == [[[0, 128, 255], [0, 1, 255]], [[0, 0, 64], [255, 1, 0]]]
        assert [p.name for p in tmp_path.iterdir()] == ["a.png"]  # no temp file left
        assert images.encode_png(rgb) == path.read_bytes()
        with pytest.raises(images.ImageError, match=r"\[H, W, 3\]"):
            images.write_png(tmp_path / "b.png", np.zeros((4, 4)))
        images.write_png(tmp_path / "new" / "dir" / "c.png", rgb)  # parent folders are created
        assert (tmp_path / "new" / "dir" / "c.png").is_file()
        (tmp_path / "file").write_text("")
        with pytest.raises(images.ImageError, match="cannot create folder"):
            images.write_png(tmp_path / "file" / "d.png", rgb)


class TestExr:
    """EXRs keep RGBA and Z in float32 (half for colour on request), channels in order."""

    def test_exr_float_and_half(self, tmp_path):
        rng = np.random.default_rng(0)
        rgb = rng.random((5, 7, 3)).astype(np.float32)
        depth = (rng.random((5, 7)) * 100 + 1).astype(np.float32)
        alpha = rng.random((5, 7)).astype(np.float32)
        full = images.read_image(images.write_exr(tmp_path / "f.exr", rgb, depth, alpha))
        np.testing.assert_array_equal(full, np.dstack([rgb, alpha, depth]))
        half = images.read_image(images.write_exr(tmp_path / "h.exr", rgb, depth, alpha, half=True))
        np.testing.assert_allclose(half[..., :4], np.dstack([rgb, alpha]), atol=1e-3)
        np.testing.assert_array_equal(half[..., 4], depth)  # Z stays float32
        assert images.channel_names(tmp_path / "h.exr") == ["R", "G", "B", "A", "Z"]
        data = images.encode_exr(rgb)
        assert data[:4] == b"v/1\x01"
        assert images.channel_names(images.write_exr(tmp_path / "rgb.exr", rgb)) == ["R", "G", "B"]
        with pytest.raises(images.ImageError, match="depth"):
            images.write_exr(tmp_path / "x.exr", rgb, depth=np.zeros((3, 3)))


class TestDepthPng:
    """Depth PNGs are bright near, dark far, black where nothing was hit."""

    def test_depth_png_near_is_bright(self, tmp_path):
        depth = np.tile(np.linspace(1.0, 10.0, 16, dtype=np.float32), (4, 1))
        opacity = np.ones_like(depth)
        opacity[:, -2:] = 0.0  # nothing hit there: black
        col = images.colorize_depth(depth, opacity)
        lum = col.mean(-1)
        assert np.all(np.diff(lum[0, :-2]) <= 1e-6) and lum[0, 0] > 0.8 and lum[0, -1] == 0
        near, far = images.depth_range(depth, opacity)
        assert 1.0 <= near < far <= 10.0
        images.depth_to_png(tmp_path / "d.png", depth, opacity)
        assert images.read_image(tmp_path / "d.png").shape == (4, 16, 3)
        nan = images.colorize_depth(np.full((2, 2), np.nan, np.float32))
        assert np.all(nan == 0)


class TestReadImageErrors:
    """Reading a missing or corrupt image raises ImageError naming the file."""

    def test_read_image_errors(self, tmp_path):
        with pytest.raises(images.ImageError, match="not found"):
            images.read_image(tmp_path / "none.png")
        (tmp_path / "junk.png").write_bytes(b"not a png")
        with pytest.raises(images.ImageError, match="junk.png"):
            images.read_image(tmp_path / "junk.png")
