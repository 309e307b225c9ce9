"""Pose frames (issue 13, item 1): a model carries its capture's world_from_file, and the capture's
own pose files (LLFF poses_bounds.npy, Blender / nerfstudio transforms, camera_path.json) render
through nerdf-render and /render exactly where the same cameras in the model's frame render."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from nerdf.runtime import images, serve
from nerdf.runtime.cameras import Camera
from nerdf.runtime.cli_render import main as render_main
from nerdf.runtime.contract import ContractError, SceneInfo
from nerdf.runtime.model import NerdfModel
from nerdf.runtime.poses import (
    PoseError,
    camera_to_json,
    load_pose_file,
    resolve_pose_frame,
    write_camera_path,
)

pytest.importorskip("torch")

from helpers.datasets import make_blender, make_idr, make_llff, make_nerfstudio  # noqa: E402
from helpers.students import make_student  # noqa: E402


def _export(scene: SceneInfo, path: Path) -> Path:
    from nerdf.export.onnx_export import export_student

    export_student(make_student(scene), path, bench=False)
    return path


def _capture(kind: str, root: Path) -> tuple[object, Path]:
    """(dataset, the capture's own pose file holding the test views)."""
    from nerdf.train.datasets import load_dataset

    if kind == "llff":
        make_llff(root)
        return load_dataset(root), root / "poses_bounds.npy"
    if kind == "blender":
        make_blender(root, counts=(3, 0, 2))
        return load_dataset(root), root / "transforms_test.json"
    if kind == "idr":
        make_idr(root)
        return load_dataset(root), root / "cameras_sphere.npz"
    if kind == "instant-ngp":  # instant-ngp's flavour: its own keys, a fisheye flag set false
        make_nerfstudio(root, extra={"aabb_scale": 4, "is_fisheye": False})
        return load_dataset(root), root / "transforms.json"
    make_nerfstudio(root)
    return load_dataset(root), root / "transforms.json"


CAPTURE_KINDS = ["llff", "blender", "nerfstudio", "instant-ngp", "idr"]


@pytest.fixture(scope="module", params=CAPTURE_KINDS)
def capture(request, tmp_path_factory):
    """(kind, dataset, capture pose file, model path) for a tiny capture of each format."""
    root = tmp_path_factory.mktemp(request.param)
    dataset, pose_file = _capture(request.param, root / "data")
    return request.param, dataset, pose_file, _export(dataset.scene, root / "scene.onnx")


def _render(pose: Path, model: Path, out: Path, capsys, *extra: str) -> tuple[dict, list, str]:
    code = render_main([str(pose), "-m", str(model), "-o", str(out), "--format", "exr", "--json",
                        "--threads", "1", *extra])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    return summary, [images.read_image(p)[..., :3] for p in summary["outputs"]], captured.err


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10.0 * np.log10(max(float(np.mean((a - b) ** 2)), 1e-20)))


def _test_views(kind: str, dataset) -> list[int]:
    """Indices into the capture file's frames of the dataset's test views."""
    if kind == "blender":
        return list(range(len(dataset.split["test"])))  # transforms_test.json holds just those
    return [dataset.info["view_ids"][i] for i in dataset.split["test"]]


class TestModelCarriesWorldFromFile:
    """A model exported from a capture carries its world_from_file."""

    def test_scene_carries_world_from_file(self, capture):
        kind, dataset, _, model_path = capture
        np.testing.assert_allclose(dataset.scene.world_from_file, dataset.world_from_file, atol=1e-12)
        model = NerdfModel.open(model_path, threads=1)
        np.testing.assert_allclose(model.world_from_file, dataset.world_from_file, atol=1e-12)
        assert model.metadata_json()["scene"]["world_from_file"] == dataset.scene.world_from_file
        if kind == "blender":
            np.testing.assert_array_equal(model.world_from_file, np.eye(4))
        else:
            assert not np.allclose(model.world_from_file, np.eye(4))


class TestCaptureFilesRender:
    """Capture pose files and viewer paths render where model-frame cameras do."""

    def test_capture_file_renders_like_model_frame_cameras(self, capture, tmp_path, capsys):
        kind, dataset, pose_file, model_path = capture
        test_cams, test_images = dataset.subset("test")
        ours = tmp_path / "model_frame.json"
        ours.write_text(json.dumps({"cameras": [camera_to_json(c) for c in test_cams]}))
        ref, ref_frames, _ = _render(ours, model_path, tmp_path / "ref", capsys)
        assert ref["pose_frame"] == "model" and ref["pose_format"] == "nerdf camera list"

        got, frames, err = _render(pose_file, model_path, tmp_path / "capture", capsys)
        assert got["pose_frame"] == "capture" and "capture's frame" in err
        views = _test_views(kind, dataset)
        for k, view in enumerate(views):
            same = frames[view]
            assert same.shape == ref_frames[k].shape
            assert _psnr(same, ref_frames[k]) > 60.0
            # What the issue measured: PSNR against the held-out images, both ways, within 0.1 dB.
            assert abs(_psnr(same, test_images[k]) - _psnr(ref_frames[k], test_images[k])) < 0.1

        wrong, wrong_frames, _ = _render(pose_file, model_path, tmp_path / "wrong", capsys,
                                         "--pose-frame", "model")
        assert wrong["pose_frame"] == "model"
        if kind == "blender":  # the capture's frame is the model's: nothing moves
            assert all(_psnr(wrong_frames[v], frames[v]) > 60.0 for v in views)
        else:
            assert max(float(np.abs(wrong_frames[v] - frames[v]).max()) for v in views) > 0.05

    @pytest.mark.parametrize("capture", ["llff"], indirect=True)
    def test_camera_paths_declare_their_frame(self, capture, tmp_path, capsys):
        kind, dataset, _, model_path = capture
        cams, _ = dataset.subset("test")
        # Written by nerdf (make-path, the pipeline): model frame, whatever the model carries.
        write_camera_path(tmp_path / "ours.json", cams)
        ref, ref_frames, _ = _render(tmp_path / "ours.json", model_path, tmp_path / "a", capsys)
        assert ref["pose_frame"] == "model" and ref["pose_format"] == "nerfstudio camera_path"
        # A viewer's path made in the capture's frame (no nerdf_frame key): auto reads it there.
        file_cams = [Camera(dataset.info["file_c2w"][i], c.fx, c.fy, c.cx, c.cy, c.width, c.height)
                     for c, i in zip(cams, dataset.split["test"])]
        np.testing.assert_allclose(dataset.file_to_loaded(file_cams[0].c2w), cams[0].c2w, atol=1e-9)
        write_camera_path(tmp_path / "viewer.json", file_cams, frame=None)
        got, frames, _ = _render(tmp_path / "viewer.json", model_path, tmp_path / "b", capsys)
        assert got["pose_frame"] == "capture"
        assert all(_psnr(f, r) > 60.0 for f, r in zip(frames, ref_frames))


class TestWithoutWorldFromFile:
    """Old models and scenes without world_from_file use the model frame; bad matrices fail."""

    def test_old_model_without_world_from_file_renders_in_model_frame(self, tmp_path, capsys):
        from nerdf.train.datasets import load_dataset

        make_llff(tmp_path / "data")
        dataset = load_dataset(tmp_path / "data")
        old_scene = dataclasses.replace(dataset.scene, world_from_file=None)
        model_path = _export(old_scene, tmp_path / "old.onnx")
        assert NerdfModel.open(model_path, threads=1).world_from_file is None
        pose = tmp_path / "data" / "poses_bounds.npy"
        summary, frames, err = _render(pose, model_path, tmp_path / "old", capsys)
        assert summary["pose_frame"] == "model" and "carries no world_from_file" in err
        assert len(frames) == 10
        code = render_main([str(pose), "-m", str(model_path), "-o", str(tmp_path / "x"),
                            "--pose-frame", "capture"])
        assert code == 2 and "world_from_file" in capsys.readouterr().err
        assert not (tmp_path / "x").exists()

    def test_old_scene_dicts_and_bad_matrices(self):
        base = {"kind": "bounded", "near": 2.0, "far": 6.0, "background": [1.0, 1.0, 1.0]}
        assert SceneInfo.from_dict(base).world_from_file is None  # an old checkpoint's scene
        m = np.diag([2.0, 2.0, 2.0, 1.0])
        m[:3, 3] = [1.0, -2.0, 3.0]
        scene = SceneInfo.from_dict({**base, "world_from_file": m})
        assert scene.world_from_file == m.tolist()
        assert SceneInfo.from_dict(json.loads(json.dumps(scene.to_dict()))) == scene
        for bad, text in ((np.eye(3), "4x4"), (np.diag([1.0, 2.0, 1.0, 1.0]), "rotation"),
                          (np.diag([-1.0, 1.0, 1.0, 1.0]), "handedness"),
                          ([[float("nan")] * 4] * 4, "finite")):
            with pytest.raises(ContractError, match=text):
                SceneInfo.from_dict({**base, "world_from_file": bad})


class TestResolvePoseFrame:
    """auto means the capture frame only for capture files and a model that can map it."""

    def test_resolve_pose_frame(self):
        m = np.eye(4)
        assert resolve_pose_frame("auto", "llff poses_bounds.npy", m) == "capture"
        assert resolve_pose_frame("auto", "llff poses_bounds.npy", None) == "model"
        assert resolve_pose_frame("auto", "nerdf camera list", m) == "model"
        assert resolve_pose_frame("auto", "nerfstudio camera_path", m, declared="model") == "model"
        assert resolve_pose_frame("capture", "nerdf camera json", m) == "capture"
        with pytest.raises(PoseError, match="world_from_file"):
            resolve_pose_frame("capture", "blender transforms", None, where="p.json")
        with pytest.raises(PoseError, match="pose frame"):
            resolve_pose_frame("file", "blender transforms", m)


class TestServePoseFrame:
    """/info reports the pose frames and /render applies pose_frame."""

    @pytest.mark.parametrize("capture", ["nerfstudio"], indirect=True)
    def test_serve_reports_and_applies_the_pose_frame(self, capture):
        kind, dataset, _, model_path = capture
        model = NerdfModel.open(model_path, threads=1)
        service = serve.RenderService(model, serve.Limits())
        info = json.loads(service.info_body)
        assert info["server"]["pose_frames"] == ["model", "capture"]
        assert info["scene"]["world_from_file"] == dataset.scene.world_from_file
        cam = dataset.cameras[0]
        file_c2w = dataset.info["file_c2w"][0]
        in_model = json.dumps(camera_to_json(cam)).encode()
        in_capture = json.dumps({**camera_to_json(cam), "camera_to_world": file_c2w.tolist()}).encode()
        a, _, ha = service.render(in_model, "format=exr")
        b, _, hb = service.render(in_capture, "format=exr&pose_frame=capture")
        c, _, hc = service.render(in_capture, "format=exr")
        assert (ha["X-Nerdf-Pose-Frame"], hb["X-Nerdf-Pose-Frame"], hc["X-Nerdf-Pose-Frame"]) == \
            ("model", "capture", "model")
        assert a == b and a != c
        with pytest.raises(serve.HTTPError, match="pose_frame"):
            service.render(in_model, "pose_frame=sideways")
        with pytest.raises(serve.HTTPError, match="camera_to_world"):
            service.render(b"{}", "pose_frame=capture")


class TestReadersAgree:
    """The training loader and the renderer read a capture into identical cameras."""

    @pytest.mark.parametrize("kind", CAPTURE_KINDS)
    def test_both_readers_give_identical_cameras(self, kind, tmp_path):
        """The training loader and the renderer read a capture file through the same reader
        (runtime.capture_files): same poses in the model's frame, same intrinsics at the same size."""
        dataset, pose_file = _capture(kind, tmp_path / "data")
        # As nerdf-render reads it: the model's default camera fills what a Blender file leaves out.
        got = load_pose_file(pose_file, world_from_file=dataset.scene.world_from_file,
                             default_camera=dataset.scene.default_camera)
        assert got.frame == "capture" and got.format == dataset.info["capture_format"]
        views = _test_views(kind, dataset) if kind == "blender" else dataset.info["view_ids"]
        loaded = dataset.subset("test")[0] if kind == "blender" else dataset.cameras
        assert len(loaded) == len(views)
        for ref, view in zip(loaded, views):
            cam = got.cameras[view]
            np.testing.assert_allclose(cam.c2w, ref.c2w, atol=1e-9)
            assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == pytest.approx(
                (ref.fx, ref.fy, ref.cx, ref.cy, ref.width, ref.height), rel=1e-12)
