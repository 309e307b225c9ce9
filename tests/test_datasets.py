"""Dataset loaders, a class per behaviour: synthetic LLFF / Blender / nerfstudio / IDR folders
with real PNGs, lens distortion, bad inputs, and (when ../shared/data exists) the development
datasets."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from helpers.datasets import (
    SHARED_DATA,
    corrupt_png,
    make_blender,
    make_idr,
    make_llff,
    make_nerfstudio,
    to_llff_rows,
    write_png,
)
from helpers.poses import forward_facing_poses, orbit_poses
from nerdf.runtime.camera_paths import average_pose
from nerdf.runtime.cameras import Camera, project
from nerdf.train.dataset_plan import DatasetError
from nerdf.train.dataset_summary import format_summary, summary
from nerdf.train.datasets import Dataset, detect_format, load_dataset

# ----------------------------------------------------------------------------------------------
# Bad-input cases (TestBadInput)


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _big_png(path: Path) -> None:
    # Large enough that half the file cuts into the pixel data, not the header.
    write_png(path, np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))


LLFF_CASES = {
    "missing image": (lambda r: (r / "images" / "IMG_004.png").unlink(),
                      r"images.*9 images but poses_bounds\.npy has 10 poses"),
    "wrong shape": (lambda r: np.save(r / "poses_bounds.npy", np.ones((10, 16))),
                    r"poses_bounds\.npy.*\(N, 17\)"),
    "not npy": (lambda r: (r / "poses_bounds.npy").write_bytes(b"garbage"),
                r"poses_bounds\.npy.*npy"),
    "nan pose": (lambda r: np.save(r / "poses_bounds.npy", np.full((10, 17), np.nan)),
                 r"poses_bounds\.npy.*finite"),
    "corrupt image": (lambda r: corrupt_png(r / "images" / "IMG_003.png"), r"IMG_003\.png"),
    "odd image size": (lambda r: write_png(r / "images" / "IMG_005.png",
                                           np.zeros((10, 16, 3), np.uint8)),
                       r"IMG_005\.png.*16x10"),
    "no image folder": (lambda r: [p.unlink() for p in (r / "images").iterdir()]
                        and (r / "images").rmdir(), r"no image folder"),
    "bad depth shape": (lambda r: np.save(r / "depth.npy", np.zeros((10, 3, 3), np.float32)),
                        r"depth\.npy.*shape"),
    "scene.json": (lambda r: (r / "scene.json").write_text("{oops"), r"scene\.json.*JSON"),
}


BLENDER_CASES = {
    "malformed json": (lambda r: (r / "transforms_val.json").write_text('{"frames": [,]}'),
                       r"transforms_val\.json.*malformed JSON"),
    "no frames": (lambda r: _edit_json(r / "transforms_train.json", lambda d: d.pop("frames")),
                  r"transforms_train\.json.*'frames'"),
    "no angle": (lambda r: _edit_json(r / "transforms_test.json",
                                      lambda d: d.pop("camera_angle_x")),
                 r"transforms_test\.json.*camera_angle_x"),
    "frame key": (lambda r: _edit_json(r / "transforms_train.json",
                                       lambda d: d["frames"][1].pop("transform_matrix")),
                  r"transforms_train\.json: frame 1.*transform_matrix"),
    "matrix shape": (lambda r: _edit_json(r / "transforms_val.json",
                                          lambda d: d["frames"][0].update(
                                              transform_matrix=np.eye(3).tolist())),
                     r"transforms_val\.json: frame 0: transform_matrix row 0 must have 4 numbers"),
    "matrix not rotation": (lambda r: _edit_json(r / "transforms_val.json",
                                                 lambda d: d["frames"][1].update(
                                                     transform_matrix=np.diag([2.0, 2, 2, 1]).tolist())),
                            r"transforms_val\.json: frame 1.*orthonormal"),
    "missing image": (lambda r: (r / "train" / "r_2.png").unlink(),
                      r"transforms_train\.json: frame 2 \(file_path './train/r_2'\).*not found"),
    "corrupt image": (lambda r: corrupt_png(r / "test" / "r_1.png"), r"test/r_1\.png"),
    "angle type": (lambda r: _edit_json(r / "transforms_train.json",
                                        lambda d: d.update(camera_angle_x="wide")),
                   r"transforms_train\.json: frame 0: camera_angle_x must be a number"),
    "top level list": (lambda r: (r / "transforms_train.json").write_text("[1, 2]"),
                       r"transforms_train\.json.*JSON object"),
    "bad depth": (lambda r: np.save(r / "depth_train.npy", np.zeros((3, 2, 2), np.float32)),
                  r"depth_train\.npy.*shape"),
}


# ----------------------------------------------------------------------------------------------
# Development datasets (TestSharedData; skipped when ../shared/data is absent)


def _shared(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    return path


def _finite_poses(d: Dataset) -> None:
    assert all(np.all(np.isfinite(c.c2w)) for c in d.cameras)


# ----------------------------------------------------------------------------------------------
# The tests, a class per behaviour


class TestLLFF:
    """LLFF: recentring, forward-facing NDC or bounded, resolution defaults, factors, depth."""

    def test_llff_loads_recentred_forward_facing(self, tmp_path):
        truth = make_llff(tmp_path / "ff")
        d = load_dataset(tmp_path / "ff")
        assert isinstance(d, Dataset) and d.format == "llff"
        assert len(d.cameras) == 10 and d.images.shape == (10, 12, 16, 3)
        assert d.images.dtype == np.float32 and (d.width, d.height) == (16, 12)
        assert d.split == {"train": [1, 2, 3, 4, 5, 6, 7, 9], "test": [0, 8]}
        assert np.abs(d.images - truth["pixels"] / 255.0).max() <= 1 / 255
        assert d.depths is None and d.info["builtin"] is False

        # The loaded poses are the file's OpenGL poses moved by the similarity world_from_file.
        loaded = np.stack([c.c2w for c in d.cameras])
        moved = d.world_from_file @ truth["c2w"]
        np.testing.assert_allclose(moved[:, :3, 3], loaded[:, :3, 3], atol=1e-6)
        np.testing.assert_allclose(moved[:, :3, :3] / d.scale, loaded[:, :3, :3], atol=1e-6)
        np.testing.assert_allclose(d.file_to_loaded(truth["c2w"]), loaded, atol=1e-6)
        np.testing.assert_allclose(d.info["file_c2w"], truth["c2w"], atol=1e-12)
        np.testing.assert_allclose(d.world_from_file[:3, :3].T @ d.world_from_file[:3, :3],
                                   d.scale ** 2 * np.eye(3), atol=1e-9)

        # The average pose (mean centre, mean back axis, mean up) is the identity.
        np.testing.assert_allclose(loaded[:, :3, 3].mean(0), 0.0, atol=1e-9)
        z = loaded[:, :3, 2].sum(0)
        np.testing.assert_allclose(z / np.linalg.norm(z), [0, 0, 1], atol=1e-9)
        up = loaded[:, :3, 1].sum(0)
        assert abs(up[0]) < 1e-9 and up[1] > 0
        np.testing.assert_allclose(average_pose(loaded), np.eye(4), atol=1e-9)

        # Bounds scaled so that 0.75 * min(near) = 1.
        assert d.scale == pytest.approx(1 / (0.75 * truth["bounds"].min()))
        np.testing.assert_allclose(d.info["bounds"], truth["bounds"] * d.scale)

        # Same world point, same pixel, before and after (checks the LLFF axis conversion).
        point = truth["c2w"][3] @ np.array([0.3, -0.2, -5.0, 1.0])
        file_cam = Camera(truth["c2w"][3], 14.0, 14.0, 8.0, 6.0, 16, 12)
        np.testing.assert_allclose(project(d.cameras[3], (d.world_from_file @ point)[:3]),
                                   project(file_cam, point[:3]), atol=1e-9)

        s = d.scene
        assert s.kind == "ndc"
        assert s.ndc == {"width": 16, "height": 12, "focal": 14.0, "near": 1.0}
        assert s.background == [0.0, 0.0, 0.0] and s.pose_distribution == {}
        assert s.default_camera == d.cameras[1].to_dict()  # first train view
        assert s.near == pytest.approx(1 / 0.75)
        cams, imgs = d.subset("test")
        assert len(cams) == 2 and imgs.shape == (2, 12, 16, 3)
        np.testing.assert_array_equal(imgs[1], d.images[8])

    def test_llff_images_n_folder_gives_factor(self, tmp_path):
        make_llff(tmp_path / "a", full=(24, 32), focal=28.0, folder="images_2", stored=(12, 16))
        d = load_dataset(tmp_path / "a")
        assert (d.width, d.height) == (16, 12) and d.cameras[0].fx == pytest.approx(14.0)
        assert d.info["factor"] == 2 and d.info["image_dir"] == "images_2"
        assert load_dataset(tmp_path / "a", factor=2).cameras[0].fx == pytest.approx(14.0)
        # A finer images_N is area-averaged to reach the requested factor.
        quarter = load_dataset(tmp_path / "a", factor=4)
        assert (quarter.width, quarter.height, quarter.info["image_dir"]) == (8, 6, "images_2")
        assert quarter.cameras[0].fx == pytest.approx(7.0)
        with pytest.raises(DatasetError, match=r"no image folder.*images_3"):
            load_dataset(tmp_path / "a", factor=3)
        # The stored size must be hwf / N.
        make_llff(tmp_path / "b", full=(24, 32), folder="images_4", stored=(12, 16))
        with pytest.raises(DatasetError, match=r"IMG_000\.png.*hwf"):
            load_dataset(tmp_path / "b")

    def test_llff_default_factor_is_8(self, tmp_path):
        # A capture whose poses say 4x the size of images_4/, with images_8/ beside it: the default
        # is the field's factor 8 (images_8/), said in one line since images_4/ is finer; a factor
        # still chooses, silently.
        root = tmp_path / "a"
        truth = make_llff(root, full=(48, 64), focal=56.0, folder="images_4", stored=(12, 16))
        eighth = np.random.default_rng(3).integers(0, 256, size=(10, 6, 8, 3), dtype=np.uint8)
        for i in range(10):
            write_png(root / "images_8" / f"IMG_{i:03d}.png", eighth[i])
        notes = []
        d = load_dataset(root, log=notes.append)
        assert (d.width, d.height, d.info["image_dir"], d.info["factor"]) == (8, 6, "images_8", 8)
        assert d.cameras[0].fx == pytest.approx(7.0)
        assert np.abs(d.images - eighth / 255.0).max() <= 1 / 255
        four = load_dataset(root, factor=4, log=notes.append)
        assert (four.width, four.height, four.info["image_dir"]) == (16, 12, "images_4")
        assert np.abs(four.images - truth["pixels"] / 255.0).max() <= 1 / 255
        assert len(notes) == 1 and notes[0] == d.info["default_downscale"]
        assert "8x6" in notes[0] and "images_8/" in notes[0] and "factor 8" in notes[0]
        assert summary(root, log=notes.append)["width"] == 8 and len(notes) == 2
        # images_8/ alone (the shared horns layout): factor 8 is what is on disk, nothing to say.
        shutil.rmtree(root / "images_4")
        notes.clear()
        assert load_dataset(root, log=notes.append).width == 8 and notes == []

    def test_llff_large_capture_defaults_to_factor_8_with_a_message(self, tmp_path, capsys):
        # Poses for a 2400x1800 capture, only images_4/ (600x450) on disk: area-averaged x2 to 1/8.
        root = tmp_path / "big"
        truth = make_llff(root, n=3, full=(1800, 2400), focal=2000.0, folder="images_4",
                          stored=(450, 600))
        d = load_dataset(root)
        line = capsys.readouterr().err.strip()
        assert (d.width, d.height, d.info["factor"]) == (300, 225, 8)
        assert d.cameras[0].fx == pytest.approx(250.0)
        want = (truth["pixels"] / 255.0).reshape(3, 225, 2, 300, 2, 3).mean(axis=(2, 4))
        assert np.abs(d.images - want).max() < 1e-5
        assert "\n" not in line and "300x225" in line and "factor 8" in line and str(root) in line
        assert line == f"nerdf: {d.info['default_downscale']}"
        # Told otherwise, it loads what it is told, silently.
        assert load_dataset(root, factor=4).width == 600 and capsys.readouterr().err == ""

    def test_llff_factor_area_averages_images(self, tmp_path):
        truth = make_llff(tmp_path / "a", full=(12, 16), focal=14.0)
        d = load_dataset(tmp_path / "a", factor=2)
        assert d.images.shape == (10, 6, 8, 3) and d.cameras[0].fx == pytest.approx(7.0)
        assert (d.cameras[0].cx, d.cameras[0].cy) == (4.0, 3.0)
        want = (truth["pixels"] / 255.0).reshape(10, 6, 2, 8, 2, 3).mean(axis=(2, 4))
        assert np.abs(d.images - want).max() < 1e-5
        for bad in (0, 1.5, "2", True):
            with pytest.raises(DatasetError, match="factor"):
                load_dataset(tmp_path / "a", factor=bad)

    def test_llff_orbit_is_bounded(self, tmp_path):
        make_llff(tmp_path / "o", n=9, c2w=orbit_poses(9))
        d = load_dataset(tmp_path / "o")
        assert d.scene.kind == "bounded" and d.scene.ndc is None
        assert d.info["max_axis_angle_deg"] > 30
        b = d.info["bounds"]
        assert d.scene.near == pytest.approx(0.9 * b.min())
        assert d.scene.far == pytest.approx(1.1 * b.max())
        assert d.scene.pos_scale == d.scene.far
        assert load_dataset(tmp_path / "o", kind="ndc").scene.kind == "ndc"

    def test_llff_builtin_scene_with_depth(self, tmp_path):
        root = tmp_path / "builtin"
        make_llff(root, n=5)
        rng = np.random.default_rng(1)
        depth = rng.uniform(2, 9, size=(5, 12, 16)).astype(np.float32)
        np.save(root / "depth.npy", depth)
        (root / "scene.json").write_text(json.dumps(
            {"generator": "nerdf builtin", "rig": "forward", "background": [0.2, 0.3, 0.4]}))
        d = load_dataset(root)
        assert d.info["builtin"] and d.info["rig"] == "forward"
        assert d.scene.background == pytest.approx([0.2, 0.3, 0.4])
        np.testing.assert_allclose(d.depths, depth * d.scale, rtol=1e-6)
        assert summary(root)["builtin"] and summary(root)["has_depth"]

        # Per-image depth files and subset options.
        (root / "depth.npy").unlink()
        (root / "depth").mkdir()
        for i in range(5):
            np.save(root / "depth" / f"IMG_{i:03d}.npy", depth[i])
        d = load_dataset(root, splits=["train"], max_views=2)
        assert d.split == {"train": [0, 1]} and d.info["view_ids"] == [1, 2]
        np.testing.assert_allclose(d.depths, depth[1:3] * d.scale, rtol=1e-6)
        d2 = load_dataset(root, factor=2)
        want = depth.reshape(5, 6, 2, 8, 2).mean(axis=(2, 4)) * d2.scale
        np.testing.assert_allclose(d2.depths, want, rtol=1e-5)
        # The loaded frame does not depend on which views are kept.
        np.testing.assert_allclose(d.world_from_file, d2.world_from_file)


class TestBlender:
    """Blender: splits, alpha compositing, image bit depths, scene.json, the size cap."""

    def test_blender_loads_splits_and_composites(self, tmp_path):
        truth = make_blender(tmp_path / "b")
        d = load_dataset(tmp_path / "b")
        assert d.format == "blender" and d.images.shape == (7, 6, 8, 3)
        assert d.split == {"train": [0, 1, 2], "val": [3, 4], "test": [5, 6]}
        focal = 0.5 * 8 / np.tan(0.4)
        cam = d.cameras[0]
        assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((focal, focal, 4.0, 3.0))
        np.testing.assert_allclose(np.stack([c.c2w for c in d.cameras]), np.stack(truth["c2w"]),
                                   atol=1e-12)
        np.testing.assert_array_equal(d.world_from_file, np.eye(4))
        assert d.scale == 1.0
        rgba = np.stack(truth["pixels"]) / 255.0
        want = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
        assert np.abs(d.images - want).max() <= 1 / 255
        np.testing.assert_allclose(d.images[:, 0, 0], 1.0)  # transparent -> white
        s = d.scene
        assert (s.kind, s.near, s.far, s.pos_scale, s.background) == ("bounded", 2, 6, 6, [1, 1, 1])
        black = load_dataset(tmp_path / "b", background=[0, 0, 0], splits=["val"])
        assert black.split == {"val": [0, 1]}
        np.testing.assert_allclose(black.images, rgba[3:5, ..., :3] * rgba[3:5, ..., 3:], atol=1 / 255)

    def test_grey_alpha_and_16_bit_images(self, tmp_path):
        root = tmp_path / "b"
        make_blender(root, counts=(3, 0, 0))
        rng = np.random.default_rng(3)
        grey_alpha = rng.integers(0, 256, (6, 8, 2), dtype=np.uint8)
        deep = rng.integers(0, 65536, (6, 8, 3), dtype=np.uint16)
        grey = rng.integers(0, 256, (6, 8, 1), dtype=np.uint8)
        write_png(root / "train" / "r_0.png", grey_alpha)
        write_png(root / "train" / "r_1.png", deep)
        write_png(root / "train" / "r_2.png", grey)
        d = load_dataset(root, background=[0.2, 0.4, 0.6])
        g, a = grey_alpha[..., :1] / 255.0, grey_alpha[..., 1:] / 255.0
        want = g * a + np.array([0.2, 0.4, 0.6]) * (1 - a)
        assert np.abs(d.images[0] - want).max() < 1e-5
        assert np.abs(d.images[1] - deep / 65535.0).max() < 1e-5
        assert np.abs(d.images[2] - np.repeat(grey / 255.0, 3, -1)).max() < 1e-6
        half = load_dataset(root, factor=2, splits=["train"])
        assert half.images.shape == (3, 3, 4, 3)
        assert half.cameras[0].fx == pytest.approx(d.cameras[0].fx / 2)
        np.testing.assert_allclose(half.images[1], (deep / 65535.0).reshape(3, 2, 4, 2, 3).mean((1, 3)),
                                   atol=1e-5)

    def test_blender_scene_json_and_depth(self, tmp_path):
        root = tmp_path / "b"
        make_blender(root, counts=(2, 0, 1), scene={"generator": "nerdf builtin", "rig": "orbit",
                                                    "near": 1.5, "far": 7.5,
                                                    "background": [0.5, 0.5, 0.5]})
        depth = {}
        for split, n in (("train", 2), ("test", 1)):
            for i in range(n):
                depth[(split, i)] = np.full((6, 8), 3.0 + i, np.float32)
                (root / "depth" / split).mkdir(parents=True, exist_ok=True)
                np.save(root / "depth" / split / f"r_{i}.npy", depth[(split, i)])
        d = load_dataset(root)
        assert d.split == {"train": [0, 1], "test": [2]}
        assert (d.scene.near, d.scene.far, d.scene.background) == (1.5, 7.5, [0.5, 0.5, 0.5])
        assert d.info["builtin"] and d.depths.shape == (3, 6, 8)
        np.testing.assert_allclose(d.depths[:, 0, 0], [3.0, 4.0, 3.0])

    def test_blender_above_1600_px_is_downscaled_with_a_message(self, tmp_path):
        make_blender(tmp_path / "b", counts=(2, 0, 1), size=(8, 1700))
        notes = []
        d = load_dataset(tmp_path / "b", log=notes.append)
        assert (d.width, d.height, d.info["factor"]) == (850, 4, 2)
        assert len(notes) == 1 and "850x4" in notes[0] and "1600 px" in notes[0]
        full = load_dataset(tmp_path / "b", factor=1, log=notes.append)
        assert full.width == 1700 and len(notes) == 1


class TestNerfstudio:
    """nerfstudio / instant-ngp: centring and scale, named splits."""

    def test_nerfstudio_recentres_and_scales(self, tmp_path):
        truth = make_nerfstudio(tmp_path / "ns", frame_extra={2: {"fl_x": 11.0}})
        d = load_dataset(tmp_path / "ns")
        assert d.format == "nerfstudio" and d.images.shape == (10, 6, 8, 3)
        assert d.split == {"train": [1, 2, 3, 4, 5, 6, 7, 9], "test": [0, 8]}
        c = d.cameras[0]
        assert (c.fx, c.fy, c.cx, c.cy) == (9.0, 9.5, 4.1, 2.9)
        assert d.cameras[2].fx == 11.0  # per-frame keys override the top level
        centres = np.stack([c.c2w[:3, 3] for c in d.cameras])
        np.testing.assert_allclose(centres.mean(0), 0.0, atol=1e-12)
        assert np.linalg.norm(centres, axis=1).max() == pytest.approx(1.0)
        assert d.scale == pytest.approx(1 / 3.0)
        np.testing.assert_allclose(d.file_to_loaded(truth["c2w"]),
                                   np.stack([c.c2w for c in d.cameras]), atol=1e-12)
        assert (d.scene.kind, d.scene.near, d.scene.far) == ("bounded", 0.05, 2.0)
        assert np.abs(d.images - truth["pixels"] / 255.0).max() <= 1 / 255

    def test_nerfstudio_named_splits_and_scene_json(self, tmp_path):
        names = {"train_filenames": [f"images/frame_{i:05d}.png" for i in range(6)],
                 "test_filenames": [f"images/frame_{i:05d}.png" for i in range(6, 10)]}
        make_nerfstudio(tmp_path / "ns", extra=names)
        (tmp_path / "ns" / "scene.json").write_text(json.dumps({"near": 0.3, "far": 9.0}))
        d = load_dataset(tmp_path / "ns")
        assert d.split == {"train": list(range(6)), "test": list(range(6, 10))}
        assert d.scene.near == pytest.approx(0.1) and d.scene.far == pytest.approx(3.0)


class TestIDR:
    """IDR / NeuS cameras.npz: projections decomposed, the unit-sphere frame."""

    def test_idr_cameras_decompose_into_the_unit_sphere_frame(self, tmp_path):
        truth = make_idr(tmp_path / "idr")
        d = load_dataset(tmp_path / "idr")
        assert d.format == "idr" and d.info["capture_format"] == "idr cameras.npz"
        np.testing.assert_allclose(d.info["file_c2w"], truth["c2w"][d.info["view_ids"]], atol=1e-9)
        np.testing.assert_allclose(d.world_from_file, np.linalg.inv(truth["scale_mat"]), atol=1e-12)
        cam = d.cameras[0]
        assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((9.0, 9.5, 4.2, 2.8))
        # Loaded frame: the object's sphere is the unit sphere; the orbit sits at (3 cos, 3 sin, 1).
        dist = [np.linalg.norm(c.c2w[:3, 3]) for c in d.cameras]
        np.testing.assert_allclose(dist, np.sqrt(10.0), rtol=1e-9)
        assert d.scene.near < 2.0 < 4.0 < d.scene.far
        np.testing.assert_allclose(d.images[0], truth["pixels"][d.info["view_ids"][0]] / 255.0,
                                   atol=1e-6)

    def test_idr_bad_input(self, tmp_path):
        make_idr(tmp_path / "a")
        (tmp_path / "a" / "image" / "000003.png").unlink()
        with pytest.raises(DatasetError, match=r"image.*7 images but cameras_sphere\.npz has 8"):
            load_dataset(tmp_path / "a")
        make_idr(tmp_path / "b")
        data = dict(np.load(tmp_path / "b" / "cameras_sphere.npz"))
        data["world_mat_2"] = np.zeros((4, 4))
        np.savez(tmp_path / "b" / "cameras_sphere.npz", **data)
        with pytest.raises(DatasetError, match=r"cameras_sphere\.npz: frame 2: world_mat_2 is singular"):
            load_dataset(tmp_path / "b")
        make_idr(tmp_path / "c")
        data = dict(np.load(tmp_path / "c" / "cameras_sphere.npz"))
        data["scale_mat_1"] = data["scale_mat_1"] * 2
        np.savez(tmp_path / "c" / "cameras_sphere.npz", **data)
        with pytest.raises(DatasetError, match=r"scale_mat_<i> differ"):
            load_dataset(tmp_path / "c")

    def test_decompose_projection_round_trip(self):
        from nerdf.runtime.capture_files import decompose_projection

        rng = np.random.default_rng(3)
        for _ in range(20):
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            R = q * np.sign(np.linalg.det(q))
            t = rng.normal(size=3) * 5
            K = np.array([[rng.uniform(50, 900), rng.uniform(-1e-3, 1e-3), rng.uniform(0, 500)],
                          [0, rng.uniform(50, 900), rng.uniform(0, 400)], [0, 0, 1]])
            P = rng.uniform(0.1, 10) * rng.choice([-1, 1]) * K @ np.hstack([R, t[:, None]])
            K_got, c2w = decompose_projection(P)
            np.testing.assert_allclose(K_got, K, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(c2w[:3, 3], -R.T @ t, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(c2w[:3, :3] @ np.diag([1, -1, -1]), R.T, atol=1e-9)


class TestDistortion:
    """Lens distortion: undistorted on load or ignored when asked, never dropped."""

    def test_nerfstudio_distortion_is_undistorted_or_ignored_never_dropped(self, tmp_path):
        pytest.importorskip("kornia")
        make_nerfstudio(tmp_path / "ns", size=(24, 32), extra={"fl_x": 30.0, "fl_y": 30.0,
                                                               "cx": 16.0, "cy": 12.0, "k1": 0.2})
        with pytest.warns(UserWarning, match=r"transforms\.json.*k1.*--ignore-distortion"):
            raw = load_dataset(tmp_path / "ns", distortion="ignore")
        d = load_dataset(tmp_path / "ns")
        # Pincushion (k1 > 0): the undistorted view zooms in until no output pixel falls outside.
        [lens] = d.info["lens"][:1]
        assert lens["coefficients"] == {"k1": 0.2} and lens["zoom"] > 1.0
        assert d.cameras[0].fx == pytest.approx(30.0 * lens["zoom"])
        assert raw.cameras[0].fx == pytest.approx(30.0)
        assert not np.allclose(d.images, raw.images)
        assert len(d.info["lens"]) == len(d.cameras)
        make_nerfstudio(tmp_path / "f", frame_extra={3: {"p2": 0.001}})
        d = load_dataset(tmp_path / "f")
        assert [e["view"].endswith("frame 3") for e in d.info["lens"]] == [True]
        # A fisheye (Kannala-Brandt) capture is undistorted too.
        make_nerfstudio(tmp_path / "fish", size=(24, 32), extra={
            "camera_model": "OPENCV_FISHEYE", "fl_x": 20.0, "fl_y": 20.0, "cx": 16.0, "cy": 12.0,
            "k1": 0.05, "k2": 0.01})
        d = load_dataset(tmp_path / "fish")
        assert d.info["lens"][0]["fisheye"] and d.info["lens"][0]["zoom"] >= 1.0
        # What cannot be undistorted is refused, naming the field and the flag that overrides.
        make_nerfstudio(tmp_path / "k4", extra={"k4": 0.01})
        with pytest.raises(DatasetError, match=r"k4.*--ignore-distortion"):
            load_dataset(tmp_path / "k4")
        make_nerfstudio(tmp_path / "eq", extra={"camera_model": "EQUIRECTANGULAR"})
        with pytest.raises(DatasetError, match="camera_model 'EQUIRECTANGULAR'"):
            load_dataset(tmp_path / "eq")

    def test_undistort_round_trip_against_kornia_inverse(self):
        """A photo made through a lens (by kornia's undistort_points, the inverse map) comes back
        as the pinhole image of the zoomed camera: the pattern seen at each pixel's ray matches."""
        torch = pytest.importorskip("torch")
        from kornia.geometry.calibration import undistort_points

        from nerdf.train.undistort import Lens, fill_zoom, undistort_image

        def pattern(x, y):  # smooth, so bilinear interpolation error stays small
            return 0.5 + 0.4 * np.sin(3.0 * x) * np.cos(2.0 * y)

        w, h, f = 160, 120, 150.0
        for coeffs in ({"k1": 0.15, "k2": 0.05}, {"k1": -0.2, "p1": 0.003, "p2": -0.002}):
            lens = Lens(f, f, 80.0, 60.0, w, h, coeffs, fisheye=False, where="test")
            v, u = np.mgrid[0:h, 0:w] + 0.5
            K = torch.tensor([[f, 0, 80.0], [0, f, 60.0], [0, 0, 1]], dtype=torch.float64)
            dist = torch.tensor([coeffs.get("k1", 0), coeffs.get("k2", 0), coeffs.get("p1", 0),
                                 coeffs.get("p2", 0), 0.0], dtype=torch.float64)
            pts = torch.from_numpy(np.stack([u.ravel(), v.ravel()], -1))
            ideal = undistort_points(pts, K, dist, num_iters=20).numpy()
            photo = pattern((ideal[:, 0] - 80.0) / f, (ideal[:, 1] - 60.0) / f).reshape(h, w)
            zoom = fill_zoom(lens)
            assert (zoom > 1.0) == (coeffs["k1"] > 0)  # pincushion zooms in, barrel keeps zoom 1
            out = undistort_image(np.repeat(photo[..., None], 3, -1), lens, zoom)[..., 0]
            want = pattern((u - 80.0) / (f * zoom), (v - 60.0) / (f * zoom))
            assert np.abs(out - want)[4:-4, 4:-4].max() < 0.01


class TestBadInput:
    """Bad input: every case raises DatasetError naming the file (and the field)."""

    @pytest.mark.parametrize("case", list(LLFF_CASES))
    def test_llff_bad_input(self, tmp_path, case):
        make_llff(tmp_path / "x")
        edit, pattern = LLFF_CASES[case]
        edit(tmp_path / "x")
        with pytest.raises(DatasetError, match=pattern):
            load_dataset(tmp_path / "x")

    def test_truncated_image_fails_on_read(self, tmp_path):
        make_llff(tmp_path / "x", n=3)
        target = tmp_path / "x" / "images" / "IMG_001.png"
        _big_png(target)
        for i in (0, 2):
            _big_png(tmp_path / "x" / "images" / f"IMG_{i:03d}.png")
        np.save(tmp_path / "x" / "poses_bounds.npy",
                to_llff_rows(forward_facing_poses(3, np.random.default_rng(0)), (64, 64, 50.0),
                             np.tile([2.0, 9.0], (3, 1))))
        _truncate(target)
        summary(tmp_path / "x")  # headers are intact
        with pytest.raises(DatasetError, match=r"IMG_001\.png.*decode"):
            load_dataset(tmp_path / "x")

    @pytest.mark.parametrize("case", list(BLENDER_CASES))
    def test_blender_bad_input(self, tmp_path, case):
        make_blender(tmp_path / "b")
        edit, pattern = BLENDER_CASES[case]
        edit(tmp_path / "b")
        with pytest.raises(DatasetError, match=pattern):
            load_dataset(tmp_path / "b")

    def test_partial_depth_is_nan_and_depth_shape_names_the_file(self, tmp_path):
        root = tmp_path / "b"
        make_blender(root, counts=(2, 1, 0))
        (root / "depth" / "train").mkdir(parents=True)
        np.save(root / "depth" / "train" / "r_0.npy", np.ones((6, 8), np.float32))
        np.save(root / "depth" / "r_1.npy", np.full((6, 8), 2.0, np.float32))  # by stem
        # The built-in orbit writer leaves val/ without depth: those views are NaN, with a warning.
        with pytest.warns(UserWarning, match=r"no depth map for 1 of 3 views.*val/r_0\.png"):
            d = load_dataset(root)
        assert d.info["depth_missing"] == [2]
        np.testing.assert_array_equal(d.depths[:2, 0, 0], [1.0, 2.0])
        assert np.isnan(d.depths[2]).all()
        d = load_dataset(root, splits=["train"])  # nothing missing among the kept views: no warning
        assert d.info["depth_missing"] == [] and np.isfinite(d.depths).all()
        np.save(root / "depth" / "r_1.npy", np.zeros((3, 8), np.float32))
        with pytest.raises(DatasetError, match=r"r_1\.npy.*shape"):
            load_dataset(root, splits=["train"])

    def test_nerfstudio_bad_input(self, tmp_path):
        make_nerfstudio(tmp_path / "a", extra={"w": 99})
        with pytest.raises(DatasetError, match=r"transforms\.json.*'w'"):
            load_dataset(tmp_path / "a")
        make_nerfstudio(tmp_path / "b", extra={"fl_x": None})
        with pytest.raises(DatasetError, match=r"transforms\.json.*fl_x"):
            load_dataset(tmp_path / "b")
        make_nerfstudio(tmp_path / "c", extra={"train_filenames": ["images/nope.png"]})
        with pytest.raises(DatasetError, match=r"train_filenames.*nope"):
            load_dataset(tmp_path / "c")

    def test_no_dataset_and_options(self, tmp_path):
        with pytest.raises(DatasetError, match="no such file"):
            load_dataset(tmp_path / "missing")
        (tmp_path / "empty").mkdir()
        with pytest.raises(DatasetError, match=r"empty.*no dataset found"):
            load_dataset(tmp_path / "empty")
        make_blender(tmp_path / "b", counts=(1, 1, 1))
        assert detect_format(tmp_path / "b" / "transforms_val.json") == ("blender", tmp_path / "b")
        with pytest.raises(DatasetError, match="split"):
            load_dataset(tmp_path / "b", splits=["holdout"])
        with pytest.raises(DatasetError, match="background"):
            load_dataset(tmp_path / "b", background=[1, 1])
        with pytest.raises(DatasetError, match="max_views"):
            load_dataset(tmp_path / "b", max_views=0)


class TestSummary:
    """summary / format_summary: the plan alone, no pixels."""

    def test_summary_and_format(self, tmp_path):
        make_llff(tmp_path / "ff")
        s = summary(tmp_path / "ff")
        json.dumps(s)  # JSON-ready
        for key in ("format", "n_train", "n_test", "width", "height", "near", "far", "ndc",
                    "n_val", "n_views", "kind", "focal", "background"):
            assert key in s
        counts = (s["n_views"], s["n_train"], s["n_test"], s["n_val"])
        assert s["format"] == "llff" and counts == (10, 8, 2, 0)
        assert (s["width"], s["height"], s["kind"], s["ndc"]) == (16, 12, "ndc", True)
        text = format_summary(s)
        assert "llff" in text and "16x12" in text and "8 train" in text and "NDC" in text
        make_blender(tmp_path / "b")
        text = format_summary(summary(tmp_path / "b"))
        assert "2 val" in text and "bounded" in text


class TestSharedData:
    """The development datasets (skipped when ../shared/data is absent)."""

    def test_shared_llff_horns(self):
        t0 = time.perf_counter()
        d = load_dataset(_shared("llff_horns"))
        print(f"llff_horns load {time.perf_counter() - t0:.2f} s")
        assert d.images.shape == (62, 378, 504, 3)
        assert d.scene.kind == "ndc" and d.cameras[0].fx == pytest.approx(421.103, abs=0.01)
        assert (len(d.split["train"]), len(d.split["test"])) == (54, 8)
        assert d.scene.ndc["focal"] == pytest.approx(421.103, abs=0.01)
        _finite_poses(d)

    def test_shared_blender_lego(self):
        root = _shared("blender_lego_400")
        s = summary(root)
        assert (s["n_train"], s["n_val"], s["n_test"]) == (100, 100, 200)
        assert (s["width"], s["height"]) == (400, 400)
        t0 = time.perf_counter()
        d = load_dataset(root, splits=["train"])
        print(f"blender_lego_400 train load {time.perf_counter() - t0:.2f} s")
        assert d.images.shape == (100, 400, 400, 3)
        assert d.cameras[0].fx == pytest.approx(555.555, abs=0.01)
        assert d.scene.background == [1.0, 1.0, 1.0] and (d.scene.near, d.scene.far) == (2.0, 6.0)
        _finite_poses(d)

    def test_shared_llff_beer_360(self):
        t0 = time.perf_counter()
        d = load_dataset(_shared("llff_beer_360"), factor=8)
        print(f"llff_beer_360 factor 8 load {time.perf_counter() - t0:.2f} s")
        assert d.images.shape == (71, 160, 90, 3) and (d.width, d.height) == (90, 160)
        assert d.scene.kind == "bounded" and d.info["max_axis_angle_deg"] > 60
        assert d.cameras[0].fx == pytest.approx(1105.13 / 8, abs=0.01)
        assert (len(d.split["train"]), len(d.split["test"])) == (62, 9)
        _finite_poses(d)
