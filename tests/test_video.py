"""runtime/video.py and nerdf-render --video: the mp4 decodes back (same library, PyAV) with the
frame count, size and fps asked for; odd sizes, bad paths and bad frames leave no partial file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers.pose_documents import pose_file
from nerdf.runtime import video
from nerdf.runtime.cli_render import main as render_main

av = pytest.importorskip("av")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    """The tiny exported NDC student that tests/test_render_cli.py renders too."""
    from helpers.students import export_ndc_model

    return export_ndc_model(tmp_path_factory.mktemp("model"))


def decode(path: Path) -> tuple[list[np.ndarray], float, str]:
    """(frames [H, W, 3] uint8, average frame rate, codec name) of a video file."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        return frames, float(stream.average_rate), stream.codec_context.name


def ramp(k: int, h: int = 24, w: int = 32) -> np.ndarray:
    """A smooth test frame (H.264 keeps it within a few levels)."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x / (w - 1), y / (h - 1), np.full((h, w), k / 10.0)], -1).astype(np.float32)


class TestWriteVideo:
    """The mp4 decodes back with the frames, size (odd ones padded) and fps asked for."""

    def test_write_video_decodes_back(self, tmp_path):
        frames = [ramp(k) for k in range(5)]
        path = video.write_video(tmp_path / "clip.mp4", frames, fps=12)
        got, fps, codec = decode(path)
        assert codec == "h264" and fps == pytest.approx(12.0)
        assert len(got) == 5 and got[0].shape == (24, 32, 3)
        assert np.abs(got[3].astype(float) - frames[3] * 255).mean() < 6  # 4:2:0 chroma, 8 bits
        assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]  # no temp file left

    def test_odd_size_and_fractional_fps(self, tmp_path):
        path = video.write_video(tmp_path / "odd.MP4", [ramp(k, 7, 9) for k in range(3)], fps=29.97)
        got, fps, _ = decode(path)
        assert len(got) == 3 and got[0].shape == (8, 10, 3)  # last row / column repeated once
        assert fps == pytest.approx(29.97, abs=1e-3)


class TestNoPartialFile:
    """Bad frames, fps, paths or a missing PyAV raise clearly, leaving no partial file."""

    def test_errors_leave_no_partial_file(self, tmp_path):
        target = tmp_path / "v.mp4"
        with pytest.raises(video.VideoError, match="frame 1 is 16x12"):
            with video.VideoWriter(target, fps=10) as w:
                w.write(ramp(0))
                w.write(ramp(1, 12, 16))
        with pytest.raises(RuntimeError):
            with video.VideoWriter(target, fps=10) as w:
                w.write(ramp(0))
                raise RuntimeError("stop")
        with pytest.raises(video.VideoError, match="no frames"):
            video.write_video(target, [], fps=10)
        with pytest.raises(video.VideoError, match=r"\[H, W, 3\]"):
            video.write_video(target, [np.zeros((4, 4))], fps=10)
        assert list(tmp_path.iterdir()) == []
        # An existing file survives a failed rewrite.
        video.write_video(target, [ramp(0)], fps=10)
        before = target.read_bytes()
        with pytest.raises(video.VideoError):
            video.write_video(target, [ramp(0), ramp(1, 12, 16)], fps=10)
        assert target.read_bytes() == before and sorted(tmp_path.iterdir()) == [target]
        for bad in (0, -1, float("nan"), True, 1e6):
            with pytest.raises(video.VideoError, match="fps"):
                video.VideoWriter(tmp_path / "x.mp4", fps=bad)
        with pytest.raises(video.VideoError, match=r"\.mp4"):
            video.VideoWriter(tmp_path / "x.avi", fps=10)
        # A folder no one can create files in (even root: /proc): OSError naming path and folder.
        with pytest.raises(OSError, match=r"nerdf_test\.mp4: cannot write to the folder /proc"):
            video.VideoWriter("/proc/nerdf_test.mp4", fps=10)

    def test_missing_pyav_names_the_extra(self, monkeypatch, tmp_path):
        import builtins

        real = builtins.__import__

        def no_av(name, *args, **kwargs):
            if name == "av":
                raise ImportError("No module named 'av'")
            return real(name, *args, **kwargs)

        monkeypatch.setattr(builtins, "__import__", no_av)
        with pytest.raises(video.VideoError, match=r"nerdf\[video\]"):
            video.VideoWriter(tmp_path / "x.mp4")
        assert not video.available() and list(tmp_path.iterdir()) == []


class TestRenderCliVideo:
    """nerdf-render --video takes the path's fps or --fps; bad video paths exit 2."""

    def test_render_cli_video_with_camera_path_fps(self, model_path, tmp_path, capsys):  # noqa: F811
        from nerdf.runtime.images import read_image
        from nerdf.runtime.poses import load_poses, write_camera_path

        default = {"fx": 30.0, "fy": 30.0, "cx": 16.0, "cy": 12.0, "width": 32, "height": 24}
        cams = load_poses(pose_file(tmp_path, n=4), default_camera=default)
        path_json = tmp_path / "camera_path.json"
        write_camera_path(path_json, cams, fps=15)
        mp4 = tmp_path / "out" / "path.mp4"
        frames = tmp_path / "frames"
        assert render_main([str(path_json), "-m", str(model_path), "-o", str(frames), "--video",
                            str(mp4), "--json", "--quiet", "--threads", "1"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["video"] == str(mp4) and summary["video_fps"] == 15
        got, fps, codec = decode(mp4)
        assert (len(got), got[0].shape, fps, codec) == (4, (24, 32, 3), 15.0, "h264")
        # The same pictures as the PNGs (the untrained model's noise is beyond crf 18 in detail,
        # not in mean colour).
        png = read_image(frames / "frame_00002.png")
        np.testing.assert_allclose(got[2].mean(axis=(0, 1)), png.mean(axis=(0, 1)) * 255, atol=4)
        # --fps beats the file's; no -o: the video only.
        only = tmp_path / "only.mp4"
        assert render_main([str(path_json), "-m", str(model_path), "--video", str(only), "--fps",
                            "8", "--quiet", "--threads", "1"]) == 0
        got, fps, _ = decode(only)
        assert (len(got), fps) == (4, 8.0)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["path.json", "camera_path.json", "out", "frames", "only.mp4"])

    def test_render_cli_bad_video_path_exits_2(self, model_path, tmp_path, capsys):  # noqa: F811
        poses = str(pose_file(tmp_path, n=2))
        blocker = tmp_path / "file.txt"
        blocker.write_text("not a folder")
        (tmp_path / "dir.mp4").mkdir()
        for bad, words in ((blocker / "v.mp4", ["v.mp4", "cannot create"]),
                           (tmp_path / "v.gif", [".mp4"]), (tmp_path / "dir.mp4", ["folder"])):
            out = tmp_path / "frames"
            code = render_main([poses, "-m", str(model_path), "-o", str(out), "--video", str(bad),
                                "--quiet"])
            err = capsys.readouterr().err
            assert code == 2, err
            errors = [line for line in err.splitlines() if line.startswith("nerdf-render: error:")]
            assert len(errors) == 1 and "Traceback" not in err
            assert all(w in errors[0] for w in words), err
            assert not out.exists()  # failed before rendering anything
        assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.mp4", "file.txt", "path.json"]
        assert list((tmp_path / "dir.mp4").iterdir()) == []
        assert render_main([poses, "-m", str(model_path), "-o", str(tmp_path / "f"), "--fps",
                            "10"]) == 2
        assert "--video" in capsys.readouterr().err
