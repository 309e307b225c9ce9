"""Slab colours (``nerdf-train student --vm-colour slabs``) and the frame pixels they shade
(``nerdf-train upsampler --shading-slabs K``): the bake, a read of some slabs, the pixels' own
rays, the student and its frame model exported at parity, and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers.scene_infos import ndc_scene
from helpers.students import TINY
from helpers.teachers import textured_teacher
from nerdf.export.onnx_export import export_student
from nerdf.export.parity import PARITY_TOL
from nerdf.runtime.cameras import camera_rays
from nerdf.runtime.model import NerdfModel
from nerdf.runtime.upsampling import frame_rays
from nerdf.train.density_integral import DensityIntegral
from nerdf.train.student import Student, StudentConfig
from nerdf.train.teacher_features import (
    check_vm_config,
    init_from_teacher,
    reference_view,
    vm_config_from_teacher,
)
from nerdf.train.upsampler import Upsampler, pixel_rays, render_frame

BOX = (1.0, 1.0, 1.0)     # inv_box: the model box is [-1, 1]^3


def _baked(sigma, colour, res_xy=(6, 5), segments=4, z_nodes=9) -> DensityIntegral:
    """A DensityIntegral with slab colours baked from sigma(u) -> [P] and colour(u) -> [P, 3]."""
    integral = DensityIntegral(list(res_xy), segments, colour=True)
    integral.bake(sigma, 1.0, z_nodes)
    integral.bake_colour(colour, 1.0)
    return integral


def _rays(n: int, seed: int = 5):
    """n NDC rays along z (o_z = -1, d_z = 2) inside the box."""
    xy = 1.6 * torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)) - 0.8
    return torch.cat([xy, torch.full((n, 1), -1.0)], -1), torch.tensor([[0.0, 0.0, 2.0]]).expand(n, -1)


def _composite(integral: DensityIntegral, o, d, slabs=None) -> torch.Tensor:
    from nerdf.train import compositing as comp
    tau, _, colours = integral.read(o, d, BOX, slabs)
    return integral.slab_colour(comp.compositing_weights(tau, torch.ones_like(tau[:, :1])),
                                colours)


def _slab_student(upsample: int = 1, shading_slabs: int = 0, seed: int = 0) -> Student:
    """A TINY NeRDF student with the textured grid teacher's slab colours (NDC scene)."""
    scene = ndc_scene()
    teacher = textured_teacher(scene)
    torch.manual_seed(seed)
    vm = vm_config_from_teacher(teacher, features="surface", density_integral=TINY["n_points"],
                                slab_colour_view=reference_view(scene.ndc))
    student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                       "grid_lr_scale": 0.0, "vm": vm, "upsample": upsample,
                                       "upsample_channels": 4,
                                       "upsample_shading_slabs": shading_slabs}), scene)
    init_from_teacher(student.grid, teacher)
    return student.eval()


class TestBake:
    """C_n(x, y) is the colour where slab n's light comes from."""

    def test_a_uniform_colour_is_every_opaque_rays_colour(self):
        rgb = torch.tensor([0.2, 0.5, 0.7])
        integral = _baked(lambda u: torch.full_like(u[:, 0], 50.0),
                          lambda u: rgb.expand(u.shape[0], 3))
        o, d = _rays(9)
        torch.testing.assert_close(_composite(integral, o, d), rgb.expand(9, 3), atol=1e-4,
                                   rtol=0)

    def test_colour_is_read_at_the_light_depth(self):
        # One opaque sheet at z = -0.4 and a colour that is z itself: the slab the sheet is in
        # is coloured by the sheet's depth, not by the slab's middle (0.25 here). The light
        # comes from the sheet's front half: within 0.008 in z of its centre, as
        # TestDensityIntegral's light depth, 0.004 in this colour.
        sheet = lambda u: 5000.0 * torch.exp(-((u[:, 2] + 0.4) / 0.003) ** 2)   # noqa: E731
        integral = _baked(sheet, lambda u: u[:, 2:3].expand(-1, 3) * 0.5 + 0.5, segments=2,
                          z_nodes=1001)
        o, d = _rays(4)
        torch.testing.assert_close(_composite(integral, o, d), torch.full((4, 3), 0.3),
                                   atol=4e-3, rtol=0)

    def test_empty_texels_take_their_lit_neighbours_colour(self):
        # Matter only where x < 0, red there: the first empty texel column takes the red (so the
        # bilinear read at the edge mixes no colour nobody sees); farther ones stay zero.
        red = torch.tensor([1.0, 0.0, 0.0])
        integral = _baked(lambda u: 50.0 * (u[:, 0] < -1e-3).float(),
                          lambda u: red.expand(u.shape[0], 3), res_xy=(7, 5), segments=1)
        table = integral.shade_table[:, 1:].view(5, 7, 3)
        assert torch.equal(integral.shade_table[:, 0], integral.log_d_table)   # log D beside
        torch.testing.assert_close(table[:, :4], red.expand(5, 4, 3))   # x = -1 .. 0
        assert float(table[:, 5:].abs().max()) == 0.0

    def test_no_colour_table_without_the_option(self):
        assert DensityIntegral([4, 4], 3).shade_table is None


class TestSomeSlabs:
    """A pixel reads only the slabs its block chose: the same numbers as those of a full read."""

    def test_chosen_slabs_read_as_the_same_columns_of_all(self):
        sigma = lambda u: 2 + torch.sin(3 * u[:, 0]) + u[:, 2]           # noqa: E731
        integral = _baked(sigma, lambda u: torch.sigmoid(u), segments=6)
        o, d = _rays(5)
        tau, s_c, colours = integral.read(o, d, BOX)
        pick = torch.tensor([[0, 2, 5]]).expand(5, -1)
        tau_k, s_k, colours_k = integral.read(o, d, BOX, pick)
        torch.testing.assert_close(tau_k, tau[:, [0, 2, 5]])
        torch.testing.assert_close(s_k, s_c[:, [0, 2, 5]])
        torch.testing.assert_close(colours_k, colours[:, :, [0, 2, 5]])
        assert colours.shape == (3, 5, 6)

    def test_all_slabs_shaded_is_the_rays_own_colour(self):
        student = _slab_student()
        o, d = _rays(16)
        grid = student.grid
        features, prior, weights = grid.slab_ray_features(o, d, student.background)
        every = torch.arange(weights.shape[1]).expand(16, -1)
        shaded = grid.shade_slabs(o, d, every, student.background)
        torch.testing.assert_close(shaded, features[:, :3], atol=1e-6, rtol=0)
        assert weights.shape == (16, TINY["n_points"])

    def test_gain_lends_the_other_slabs_light_up_to_opaque(self):
        student = _slab_student()
        o, d = _rays(16)
        grid = student.grid
        two = torch.tensor([[0, 1]]).expand(16, -1)
        plain = grid.shade_slabs(o, d, two)
        doubled = grid.shade_slabs(o, d, two, gain=torch.full((16, 1), 2.0))
        huge = grid.shade_slabs(o, d, two, gain=torch.full((16, 1), 1e6))
        from nerdf.train import compositing as comp
        tau, _, _ = grid.integral.read(o, d, grid.inv_box, two)
        opacity = comp.compositing_weights(tau, torch.ones_like(tau[:, :1])).sum(-1, keepdim=True)
        lit = (opacity[:, 0] > 1e-3) & (opacity[:, 0] < 0.4)
        assert lit.any()
        torch.testing.assert_close(doubled[lit], (2 * plain[lit]).clamp(1e-4, 1 - 1e-4))
        # however large the gain, the light stays that of an opaque ray: colour / opacity
        torch.testing.assert_close(huge[lit], (plain[lit] / opacity[lit]).clamp(1e-4, 1 - 1e-4),
                                   atol=1e-4, rtol=1e-3)

    def test_untrained_student_starts_from_the_slab_composite(self):
        # The output layer starts small (Student._start_from_prior): its colour is the slabs'.
        student = _slab_student()
        scene = student.scene
        from nerdf.export.rays import parity_rays
        o, d = (torch.from_numpy(a) for a in parity_rays(scene, 64, seed=3))
        with torch.no_grad():
            out = student(o, d)
            o_s, d_s = student.rayspace(o, d)
            features, _, _ = student.grid.slab_ray_features(o_s, d_s, student.background)
        assert float((out["rgb"] - features[:, :3]).abs().mean()) < 0.05
        assert out["slab_weights"].shape == (64, TINY["n_points"])


class TestPixelRays:
    """The frame pixels' rays rebuilt from the blocks' ones in the graph are the camera's own."""

    @pytest.mark.parametrize("factor", [2, 4])
    def test_equal_the_cameras_rays(self, factor):
        model_cam = _slab_student().scene
        from nerdf.export.rays import scene_camera
        cam = scene_camera(model_cam).resized(40, 24)
        o, d = (torch.from_numpy(a) for a in frame_rays(cam, factor))
        po, pd = pixel_rays(o, d, factor)
        ref_o, ref_d = camera_rays(cam)
        np.testing.assert_allclose(pd.reshape(-1, 3).numpy(), ref_d, atol=1e-5)
        np.testing.assert_allclose(po.reshape(-1, 3).numpy(), ref_o, atol=1e-6)

    def test_a_single_block_row_takes_the_blocks_rays(self):
        # A probe frame smaller than two blocks: no step to extrapolate along y.
        d = torch.tensor([[[0.0, 0.0, -1.0], [0.5, 0.0, -1.0]]])             # [1, 2, 3]
        _, pd = pixel_rays(torch.zeros_like(d), d, 2)
        assert pd.shape == (2, 4, 3)
        torch.testing.assert_close(pd[0], pd[1])
        torch.testing.assert_close(pd[0, :, 0], torch.tensor([-0.125, 0.125, 0.375, 0.625]))


class TestExport:
    """Both graphs carry the slab colours and match torch within the parity bound."""

    def test_ray_graph_parity_and_the_appearance_left_out(self, tmp_path):
        student = _slab_student()
        report = export_student(student, tmp_path / "s.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL
        import onnx
        graph = onnx.load(str(tmp_path / "s.onnx"))
        sizes = {tuple(i.dims) for i in graph.graph.initializer}
        res = student.config.vm["res"]
        assert (TINY["n_points"] * res[0] * res[1], 4) in sizes       # log D and rgb a slab
        # no appearance plane is read, so none travels in the graph
        assert not any(len(s) == 3 and s[-1] == student.config.vm["n_app"][0] for s in sizes)
        assert student.grid.table_bytes() == 4 * TINY["n_points"] * res[0] * res[1] * 5

    def test_frame_graph_parity_banded_and_shaded(self, tmp_path):
        student = _slab_student(upsample=2, shading_slabs=2)
        with torch.no_grad():   # a correction that varies, so the residual path is exercised
            torch.nn.init.normal_(student.upsampler.conv3.weight, std=0.05)
        report = export_student(student, tmp_path / "f.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL
        model = NerdfModel.open(tmp_path / "f.onnx")
        assert model.metadata["upsample"]["shading_slabs"] == 2
        cam = model.default_camera.resized(30, 22)
        o, d = frame_rays(cam, 2)
        with torch.no_grad():
            ref = render_frame(student, torch.from_numpy(o), torch.from_numpy(d))["rgb"]
        whole = model.render_camera(cam, chunk=10 ** 6)
        np.testing.assert_allclose(whole["rgb"], ref[:22, :30].numpy(), atol=1e-4)
        banded = model.render_camera(cam, chunk=40)
        np.testing.assert_allclose(banded["rgb"], whole["rgb"], atol=1e-5)
        tiny = model.render_camera(cam.resized(3, 2))      # one block: the probe's kind of frame
        assert np.isfinite(tiny["rgb"]).all() and tiny["rgb"].shape == (2, 3, 3)
        # the pixels' shading is in the graph: without it the frame differs
        student.upsampler.shading_slabs = 0
        with torch.no_grad():
            plain = render_frame(student, torch.from_numpy(o), torch.from_numpy(d))["rgb"]
        assert float((plain - ref).abs().max()) > 1e-2


class TestExceptions:
    def test_slab_colour_needs_the_integral(self):
        teacher = textured_teacher(ndc_scene())
        with pytest.raises(ValueError, match="--vm-density integral"):
            vm_config_from_teacher(teacher, features="surface", slab_colour_view=[1.0, 1.0])
        vm = vm_config_from_teacher(teacher, features="surface")
        with pytest.raises(ValueError, match="slab_colour_view"):
            check_vm_config({**vm, "slab_colour_view": [0.5, 0.4]})

    @pytest.mark.parametrize("view", [[1.0], [1.0, -2.0], "wide"])
    def test_bad_view_refused(self, view):
        teacher = textured_teacher(ndc_scene())
        vm = vm_config_from_teacher(teacher, features="surface", density_integral=4)
        with pytest.raises(ValueError, match="slab_colour_view"):
            check_vm_config({**vm, "slab_colour_view": view})

    def test_upsampler_refuses_shading_without_slab_colours(self):
        from nerdf.train.upsampler import UpsamplerConfig, train_upsampler
        scene = ndc_scene()
        student = Student(StudentConfig(**TINY), scene)
        with pytest.raises(ValueError, match="--vm-colour slabs"):
            train_upsampler(student, [], "forward", UpsamplerConfig(factor=2, shading_slabs=2))

    def test_shading_needs_slab_colours(self):
        with pytest.raises(ValueError, match="upsample_shading_slabs"):
            StudentConfig(**{**TINY, "upsample": 2, "upsample_shading_slabs": 2})
        with pytest.raises(ValueError, match="shading slabs"):
            Upsampler(2, 4, 1.0, 2.0, shading_slabs=-1)


@pytest.mark.slow  # trains a tiny slab student, then renders a held-out view: ~15 s
class TestSlabLightBench:
    """python -m nerdf.bench.slab_light: where a pixel's light is, on a real checkpoint and a
    dataset folder."""

    def test_shares_are_bounded_and_ordered(self, tmp_path, tiny_forward, scene_cache,
                                            monkeypatch, capsys):
        import json
        import sys

        from helpers.builtin_scenes import TINY as SCENE_TINY
        from nerdf.app.cli_train import main as train_main
        from nerdf.bench import slab_light
        from nerdf.train import builtin
        from nerdf.train.checkpoint import build_checkpoint, save_checkpoint

        dataset, _ = tiny_forward
        teacher = textured_teacher(dataset.scene)
        save_checkpoint(tmp_path / "t.pt", build_checkpoint(
            "teacher", dict(teacher.config), dataset.scene.to_dict(), teacher.state_dict()))
        size = f"{SCENE_TINY['width']}x{SCENE_TINY['height']}"
        assert train_main(["student", "--teacher", str(tmp_path / "t.pt"), "--data",
                           "builtin:forward", "--cache", str(scene_cache), "--scene-views",
                           str(SCENE_TINY["n_views"]), "--scene-size", size, "--grid", "vm",
                           "--vm-colour", "slabs", "--points", "12", "--depth", "1",
                           "--width", "16", "--steps", "2", "--batch", "64", "--quiet",
                           "--eval-every", "0", "-o", str(tmp_path / "s.pt")]) == 0
        capsys.readouterr()
        folder = builtin.builtin_dir(scene_cache, "forward", SCENE_TINY["n_views"],
                                     SCENE_TINY["width"], SCENE_TINY["height"], SCENE_TINY["seed"])
        monkeypatch.setattr(sys, "argv", ["slab_light", str(tmp_path / "s.pt"), str(folder),
                                          "--factor", "2", "--threads", "1"])
        slab_light.main()
        out = json.loads(capsys.readouterr().out)
        for stats in out["slabs_for_share"].values():
            assert 1 <= stats["median"] <= 12 and 1 <= stats["mean"] <= 12
        shares = [out["block_share"][k] for k in ("1", "2", "4", "8")]
        for share in shares:   # a pixel's own top K hold the most light any K slabs can
            assert 0.0 <= share["block"] <= share["own"] + 1e-6 <= 1.0 + 1e-5
        assert [s["block"] for s in shares] == sorted(s["block"] for s in shares)
