"""Fewer network evaluations per frame: a low-resolution ray map upsampled inside the one graph.

Geometry (block centres, bands with a halo), the upsampler (bilinear when untrained, shapes,
gradient), the exported frame graph against its torch reference, banded rendering equal to a
whole-frame render, and nerdf-train upsampler end to end on a tiny built-in scene."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from helpers.scene_infos import ndc_scene
from helpers.students import SMALL, frame_student
from nerdf.export.onnx_export import export_student
from nerdf.runtime.cameras import Camera, camera_rays
from nerdf.runtime.model import NerdfModel
from nerdf.runtime.upsampling import HALO, bands, frame_rays, lowres_camera
from nerdf.train.student import Student, StudentConfig
from nerdf.train.upsampler import Upsampler, render_frame


class TestGeometry:
    """Low-resolution pixels are the centres of the frame's f x f blocks."""

    @pytest.mark.parametrize("factor", [2, 3, 4])
    def test_lowres_rays_go_through_block_centres(self, factor):
        cam = Camera(np.eye(4), 40.0, 42.0, 20.5, 15.0, 8 * factor, 6 * factor)
        o, d = frame_rays(cam, factor)
        assert o.shape == d.shape == (6, 8, 3)
        full_o, full_d = camera_rays(cam)
        full_d = full_d.reshape(6 * factor, 8 * factor, 3)
        # The mean of a block's pixel directions is its centre's direction (pinhole: linear in u, v).
        blocks = full_d.reshape(6, factor, 8, factor, 3).mean(axis=(1, 3))
        np.testing.assert_allclose(d, blocks, atol=1e-5)

    def test_sizes_not_divisible_round_up(self):
        cam = Camera(np.eye(4), 30.0, 30.0, 25.0, 19.0, 50, 38)
        low = lowres_camera(cam, 4)
        assert (low.width, low.height) == (13, 10)

    @pytest.mark.parametrize("height,rows", [(1, 1), (10, 3), (25, 25), (25, 7)])
    def test_bands_keep_every_row_once(self, height, rows):
        kept = []
        for (r0, r1), (a, b) in bands(height, rows):
            assert 0 <= r0 < r1 <= height and 0 <= a < b <= r1 - r0
            assert a == min(HALO, r0 + a) and (r1 - r0) - b <= HALO
            kept.extend(range(r0 + a, r0 + b))
        assert kept == list(range(height))

    def test_bands_refuse_empty_bands(self):
        with pytest.raises(ValueError, match="rows per band"):
            bands(10, 0)


class TestUpsampler:
    """The convolutional upsampler: bilinear at the start, trainable, cheap."""

    def test_untrained_is_bilinear_upsampling(self):
        up = Upsampler(2, 8, near=1.0, far=10.0)
        rgb = torch.rand(1, 3, 5, 7)
        depth, opacity = torch.rand(1, 1, 5, 7) + 1.0, torch.rand(1, 1, 5, 7)
        out_rgb, out_depth, out_opacity = up(rgb, depth, opacity)
        assert out_rgb.shape == (1, 3, 10, 14) and out_depth.shape == (1, 1, 10, 14)
        bilinear = F.interpolate(rgb, scale_factor=2, mode="bilinear", align_corners=False)
        torch.testing.assert_close(out_rgb, bilinear)
        torch.testing.assert_close(out_opacity, F.interpolate(opacity, scale_factor=2,
                                                              mode="bilinear"))

    def test_gradient_reaches_every_convolution(self):
        up = Upsampler(4, 8, near=1.0, far=10.0)
        torch.nn.init.normal_(up.conv3.weight, std=0.1)
        rgb, _, _ = up(torch.rand(2, 3, 6, 6), torch.rand(2, 1, 6, 6) + 1, torch.rand(2, 1, 6, 6))
        rgb.sum().backward()
        for conv in (up.conv1, up.conv2, up.conv3):
            assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0

    def test_rgb_stays_in_range_and_depth_finite_for_extreme_depths(self):
        up = Upsampler(2, 8, near=0.1, far=100.0)
        torch.nn.init.normal_(up.conv3.weight, std=1.0)
        depth = torch.tensor([0.0, 1e-9, 1e9, 5.0]).reshape(1, 1, 2, 2)
        rgb, out_depth, _ = up(torch.rand(1, 3, 2, 2), depth, torch.rand(1, 1, 2, 2))
        assert torch.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1
        assert torch.isfinite(out_depth).all()

    @pytest.mark.parametrize("factor,channels", [(1, 8), (5, 8), (2, 0)])
    def test_bad_configuration_is_refused(self, factor, channels):
        with pytest.raises(ValueError, match="factor|channels"):
            Upsampler(factor, channels, 1.0, 2.0)

    def test_cost_per_pixel_falls_with_the_factor(self):
        scene = ndc_scene()
        full = Student(StudentConfig(**SMALL), scene).flops_per_pixel()
        two = Student(StudentConfig(**SMALL, upsample=2), scene).flops_per_pixel()
        four = Student(StudentConfig(**SMALL, upsample=4), scene).flops_per_pixel()
        assert full > two > four


class TestFrameTexture:
    """The texture read at every pixel: inert at the start, trainable, exported at parity."""

    TEXTURE = {"channels": 4, "resolution": [40, 30], "planes": 1}

    def test_untrained_texture_changes_nothing(self):
        torch.manual_seed(0)
        plain = Upsampler(2, 8, near=1.0, far=10.0)
        textured = Upsampler(2, 8, near=1.0, far=10.0, texture=self.TEXTURE)
        textured.load_state_dict(plain.state_dict(), strict=False)
        rgb, depth, opacity = torch.rand(1, 3, 5, 7), torch.rand(1, 1, 5, 7) + 1, torch.rand(1, 1, 5, 7)
        surface = torch.rand(1, 3, 5, 7) * 2 - 1
        torch.testing.assert_close(textured(rgb, depth, opacity, surface)[0],
                                   plain(rgb, depth, opacity)[0])

    def test_a_texture_needs_the_surface_points(self):
        up = Upsampler(2, 8, near=1.0, far=10.0, texture=self.TEXTURE)
        with pytest.raises(ValueError, match="surface points"):
            up(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4) + 1, torch.rand(1, 1, 4, 4))

    @pytest.mark.parametrize("planes", [1, 3])
    def test_gradient_reaches_the_texels_and_the_head(self, planes):
        torch.manual_seed(0)
        up = Upsampler(4, 8, near=1.0, far=10.0, texture={**self.TEXTURE, "planes": planes})
        surface = torch.rand(2, 3, 6, 6) * 2 - 1
        rgb, _, _ = up(torch.rand(2, 3, 6, 6), torch.rand(2, 1, 6, 6) + 1, torch.rand(2, 1, 6, 6),
                       surface)
        rgb.sum().backward()
        assert up.texture.planes.grad.abs().sum() > 0
        assert (up.texture.planes.grad.abs().sum(dim=(1, 2, 3)) > 0).all()   # every plane
        assert up.texture.decode.bias.grad.abs().sum() > 0
        # The decoding's weights learn once the texels are not all zero.
        torch.nn.init.normal_(up.texture.planes, std=0.1)
        up.zero_grad()
        rgb, _, _ = up(torch.rand(2, 3, 6, 6), torch.rand(2, 1, 6, 6) + 1, torch.rand(2, 1, 6, 6),
                       surface)
        rgb.sum().backward()
        assert up.texture.decode.weight.grad.abs().sum() > 0

    def test_texels_follow_the_surface_point(self):
        """A texture that is the x coordinate itself, decoded as itself, gives back each pixel's
        bilinearly upsampled x: the read is where the surface is."""
        up = Upsampler(2, 8, near=1.0, far=10.0,
                       texture={"channels": 1, "resolution": [33, 33], "planes": 1})
        with torch.no_grad():
            up.texture.planes.copy_(torch.linspace(-1, 1, 33).expand(1, 1, 33, 33))
            up.texture.decode.weight.fill_(1.0)      # rgb + t
            up.texture.decode.bias.zero_()
        surface = torch.rand(1, 3, 5, 5) * 1.6 - 0.8
        rgb = torch.full((1, 3, 5, 5), 0.0)
        x = up.texture.sample(F.interpolate(surface, scale_factor=2, mode="bilinear"))
        expected = F.interpolate(surface, scale_factor=2, mode="bilinear")[:, :1]
        torch.testing.assert_close(x, expected, atol=1e-5, rtol=0)
        out, _, _ = up(rgb + 0.5, torch.ones(1, 1, 5, 5), torch.ones(1, 1, 5, 5), surface)
        torch.testing.assert_close(out[:, :1], (0.5 + expected).clamp(0, 1), atol=1e-5, rtol=0)

    def test_resolution_and_planes_follow_the_scene_kind(self):
        from nerdf.train.frame_texture import texture_planes, texture_resolution
        assert texture_planes("ndc") == 1 and texture_planes("bounded") == 3
        assert texture_resolution("ndc", 504, 378) == [807, 605]     # the box is 1.6 x the image
        assert texture_resolution("bounded", 400, 300) == [400, 400]

    @pytest.mark.parametrize("texture", [{"channels": 0, "resolution": [4, 4], "planes": 1},
                                         {"channels": 2, "resolution": [1, 4], "planes": 1},
                                         {"channels": 2, "resolution": [4, 4], "planes": 2}])
    def test_bad_texture_is_refused(self, texture):
        with pytest.raises(ValueError, match="texture"):
            Upsampler(2, 8, 1.0, 2.0, texture=texture)

    def test_exported_graph_matches_torch_and_records_the_texture(self, tmp_path):
        torch.manual_seed(0)
        student = Student(StudentConfig(**SMALL, upsample=4, upsample_channels=8,
                                        upsample_texture=self.TEXTURE), ndc_scene())
        torch.nn.init.normal_(student.upsampler.texture.planes, std=0.2)
        student.eval()
        report = export_student(student, tmp_path / "t.onnx", bench=False)
        assert report["parity_max_abs"] <= 1e-4
        model = NerdfModel.open(tmp_path / "t.onnx")
        assert model.metadata["upsample"]["texture_channels"] == 4
        cam = model.default_camera.resized(50, 38)
        o, d = frame_rays(cam, 4)
        with torch.no_grad():
            ref = render_frame(student, torch.from_numpy(o), torch.from_numpy(d))["rgb"]
            student.upsampler.texture.planes.zero_()
            flat = render_frame(student, torch.from_numpy(o), torch.from_numpy(d))["rgb"]
        got = model.render_camera(cam)["rgb"]
        np.testing.assert_allclose(got, ref[:38, :50].numpy(), atol=1e-4)
        assert (ref - flat).abs().max() > 1e-2      # the texture is in the graph, not ignored


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    student = frame_student(4)
    path = tmp_path_factory.mktemp("frame") / "frame.onnx"
    report = export_student(student, path, bench=False)
    return student, path, report


class TestFrameGraph:
    """The exported frame graph: parity with torch, banded = whole, the contract."""

    def test_graph_matches_the_torch_reference(self, exported):
        student, path, report = exported
        assert report["parity_max_abs"] <= 1e-4
        model = NerdfModel.open(path)
        cam = model.default_camera.resized(50, 38)   # not a multiple of 4: rendered larger, cropped
        out = model.render_camera(cam)
        assert out["rgb"].shape == (38, 50, 3) and out["depth"].shape == (38, 50)
        o, d = frame_rays(cam, 4)
        with torch.no_grad():
            ref = render_frame(student, torch.from_numpy(o), torch.from_numpy(d))
        np.testing.assert_allclose(out["rgb"], ref["rgb"][:38, :50].numpy(), atol=1e-4)
        np.testing.assert_allclose(out["opacity"], ref["opacity"][:38, :50].numpy(), atol=1e-4)

    @pytest.mark.parametrize("chunk", [13, 60, 200])
    def test_banded_render_equals_the_whole_frame(self, exported, chunk):
        _, path, _ = exported
        model = NerdfModel.open(path)
        cam = model.default_camera.resized(64, 48)
        whole = model.render_camera(cam, chunk=10 ** 6)
        banded = model.render_camera(cam, chunk=chunk)
        for name in ("rgb", "depth", "opacity"):
            np.testing.assert_allclose(banded[name], whole[name], atol=1e-6)

    def test_metadata_records_the_factor_and_cost(self, exported):
        student, path, _ = exported
        model = NerdfModel.open(path)
        assert model.upsample == 4
        assert model.metadata["upsample"] == {"factor": 4, "halo": HALO, "channels": 8}
        assert model.metadata["flops_per_pixel"] == pytest.approx(student.flops_per_pixel())

    def test_single_rays_are_refused_with_a_clear_error(self, exported):
        _, path, _ = exported
        model = NerdfModel.open(path)
        with pytest.raises(ValueError, match="renders whole frames"):
            model.render_rays(np.zeros((4, 3)), np.ones((4, 3)))

    def test_int8_frame_graph_renders_close_to_fp32(self, tmp_path):
        student = frame_student(2, seed=1)
        report = export_student(student, tmp_path / "f.onnx", bench=False, int8=True)
        assert report["int8"]["rgb_max_abs"] < 0.1
        fp32 = NerdfModel.open(tmp_path / "f.onnx")
        int8 = NerdfModel.open(tmp_path / "f.int8.onnx")
        cam = fp32.default_camera.resized(32, 24)
        diff = np.abs(fp32.render_camera(cam)["rgb"] - int8.render_camera(cam)["rgb"])
        assert diff.mean() < 0.02


def _tiny_student(tmp_path, steps: int) -> tuple:
    """(student checkpoint, the scene flags): nerdf-train student on the tiny built-in scene."""
    from nerdf.app import cli_train
    common = ["--cache", str(tmp_path / "cache"), "--scene-views", "6", "--scene-size", "32x24"]
    student = tmp_path / "s.pt"
    assert cli_train.main(["student", "--scene", "builtin:forward", "-o", str(student),
                           "--depth", "2", "--width", "32", "--steps", str(steps), "--batch",
                           "256", "--eval-every", "0", "--quiet", *common]) == 0
    return student, common


def _fit_upsampler(student, common: list[str], out, *flags: str) -> dict:
    """nerdf-train upsampler STUDENT -o OUT FLAGS on the tiny built-in scene -> its metrics."""
    from nerdf.app import cli_train
    assert cli_train.main(["upsampler", str(student), "--data", "builtin:forward", "-o",
                           str(out), *flags, "--quiet", *common]) == 0
    return json.loads(out.with_name(out.name + ".metrics.json").read_text())["upsampler"]


class TestTrainUpsamplerCommand:
    """nerdf-train upsampler: a student in, a frame student out, scored against the photos."""

    def test_tiny_builtin_scene_end_to_end(self, tmp_path):
        from nerdf.export import cli as export_cli

        student, common = _tiny_student(tmp_path, steps=5)
        out = tmp_path / "s4.pt"
        metrics = _fit_upsampler(student, common, out, "--upsample", "4", "--frames", "2",
                                 "--steps", "3")
        assert metrics["factor"] == 4 and np.isfinite(metrics["psnr"])
        assert metrics["upsampled_minus_full_db"] == pytest.approx(
            metrics["psnr"] - metrics["full_resolution_psnr"])
        assert export_cli.main([str(out), "--no-bench"]) == 0
        assert NerdfModel.open(tmp_path / "s4.onnx").upsample == 4

    def test_texture_end_to_end(self, tmp_path):
        """--texture C: the frame student keeps its texture through the checkpoint and the
        export (recorded in the metrics and the graph's metadata)."""
        from nerdf.export import cli as export_cli

        student, common = _tiny_student(tmp_path, steps=3)
        out = tmp_path / "t2.pt"
        metrics = _fit_upsampler(student, common, out, "--upsample", "2", "--frames", "2",
                                 "--steps", "3", "--texture", "3")
        assert metrics["texture_channels"] == 3 and np.isfinite(metrics["psnr"])
        assert export_cli.main([str(out), "--no-bench"]) == 0
        model = NerdfModel.open(tmp_path / "t2.onnx")
        assert model.metadata["upsample"]["texture_channels"] == 3
        assert model.render_camera(model.default_camera)["rgb"].shape[2] == 3

    def test_photos_as_targets(self, tmp_path, capsys):
        """--photos N: N training photos join the student's renders as targets (recorded), and
        more photos than training views is refused by name, leaving no file."""
        from nerdf.app import cli_train
        from nerdf.train.upsampler import _photo_views

        student, common = _tiny_student(tmp_path, steps=3)
        out = tmp_path / "s2.pt"
        metrics = _fit_upsampler(student, common, out, "--upsample", "2", "--frames", "1",
                                 "--photos", "2", "--steps", "2")
        assert metrics["photos"] == 2 and np.isfinite(metrics["psnr"])
        capsys.readouterr()
        code = cli_train.main(["upsampler", str(student), "--data", "builtin:forward", "-o",
                               str(tmp_path / "bad.pt"), "--upsample", "2", "--photos", "99",
                               "--steps", "1", *common])
        err = capsys.readouterr().err
        assert code == 2 and "--photos" in err and "Traceback" not in err
        assert not (tmp_path / "bad.pt").exists()
        assert _photo_views(5, 3, [0] * 5) == [0, 2, 4] and _photo_views(5, 0, None) == []
        with pytest.raises(ValueError, match="training images"):
            _photo_views(5, 2, None)

    @pytest.mark.parametrize("flag,value", [("--upsample", "5"), ("--steps", "0"),
                                            ("--photos", "-1"), ("--texture", "-1")])
    def test_bad_options_exit_2_naming_the_flag(self, tmp_path, capsys, flag, value):
        from nerdf.app import cli_train
        code = cli_train.main(["upsampler", str(tmp_path / "missing.pt"), "--data",
                               "builtin:forward", "-o", str(tmp_path / "o.pt"), flag, value])
        assert code == 2 and flag in capsys.readouterr().err
