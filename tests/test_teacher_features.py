"""The student grid copied from the grid teacher (train/teacher_features.py, ``--grid vm``):
shapes, the copy (the student's features are the teacher's density and appearance), gradients,
refusals, ONNX parity, the checkpoint round trip and the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from helpers.builtin_scenes import TINY as SCENE_TINY
from helpers.scene_infos import ndc_scene
from helpers.students import TINY, make_student, vm_student, write_checkpoint
from helpers.teachers import TINY_GRID, textured_teacher
from nerdf.app.cli_train import main as train_main
from nerdf.export import onnx_export as ox
from nerdf.export.cli import main as export_main
from nerdf.export.parity import PARITY_TOL
from nerdf.export.rays import parity_rays
from nerdf.export.trace import op_histogram
from nerdf.runtime.model import NerdfModel
from nerdf.train.checkpoint import build_checkpoint, save_checkpoint
from nerdf.train.density_integral import MAX_SLAB_DEPTH, DensityIntegral
from nerdf.train.distill import load_student
from nerdf.train.grid_teacher import GridTeacher
from nerdf.train.student import Student, StudentConfig
from nerdf.train.teacher_features import (
    DEFAULT_INTEGRAL_SEGMENTS,
    DEFAULT_VM_POINT_SAMPLES,
    DensityVolume,
    TeacherFieldGrid,
    bake_density_lattice,
    check_vm_config,
    default_vm_student,
    init_from_teacher,
    vm_config_from_teacher,
)


def teacher_features(teacher: GridTeacher, x_model: torch.Tensor) -> torch.Tensor:
    """What the copy must give: log(1 + sigma) and the basis' appearance features, [1 + A, P]."""
    xn = teacher.normalise(x_model).clamp(-1, 1)
    sigma = teacher._sigma(xn)
    app = teacher.basis(teacher.app(xn))
    return torch.cat([torch.log1p(sigma)[:, None], app], -1).t()


class TestCardinality:
    """The copied grid's shapes, the student's input width and its cost follow the teacher."""

    def test_shapes_and_student_width(self):
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        student = vm_student(scene, teacher)
        assert student.grid.out_channels == 1 + TINY_GRID["app_dim"]
        plain = Student(StudentConfig(**{**TINY, "encoding": "origin,direction"}), scene)
        n, f = TINY["n_points"], 1 + TINY_GRID["app_dim"]
        assert student.in_dim() == plain.in_dim() + n * f
        assert student.grid(torch.randn(7, 3)).shape == (f, 7)
        per_point = 7 * (8 + 12) + 12 * TINY_GRID["app_dim"]   # taps x components + basis
        assert student.grid.macs_per_point() == per_point
        assert student.flops_per_ray() - plain.flops_per_ray() == 2 * n * (f * TINY["width"]
                                                                            + per_point)
        tables = sum(p.numel() for p in teacher.grid_parameters())
        assert student.grid.table_bytes() == 4 * tables
        assert student.grid.table_bytes(2) == 2 * tables

    def test_resolution_the_capture_resolves(self):
        from nerdf.train.teacher_features import resolved_scale
        cfg = {"res": [448, 448, 224], "box": [1.6, 1.6, 1.0]}
        assert resolved_scale(cfg, "ndc", 504, 378) == 1.0            # horns: finer than the grid
        assert resolved_scale(cfg, "ndc", 128, 96) == pytest.approx(1.6 * 96 / 448)
        assert resolved_scale({"res": [256] * 3, "box": [1.0] * 3}, "bounded", 100, 80) == \
            pytest.approx(100 / 256)

    def test_res_scale_halves_the_tables(self):
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        half = vm_config_from_teacher(teacher, 0.5)
        assert half["res"] == [6, 5, 4]
        student = vm_student(scene, teacher, res_scale=0.5)
        assert tuple(student.grid.density.planes[0].shape) == (5, 6, 4)   # [ry, rx, C]


class TestCopy:
    """The student starts from exactly what the teacher knows."""

    def test_features_equal_the_teachers(self):
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        student = vm_student(scene, teacher)
        x = (torch.rand(500, 3) * 2 - 1) * torch.tensor(teacher.config["box"])
        with torch.no_grad():
            mine, theirs = student.grid(x), teacher_features(teacher, x)
        assert torch.allclose(mine, theirs, atol=1e-5)

    def test_resampled_copy_keeps_the_field_close(self):
        # Half resolution of a smooth field: the features move little against their spread.
        scene = ndc_scene()
        teacher = GridTeacher(TINY_GRID, scene, seed=0).eval()
        with torch.no_grad():
            for p in teacher.grid_parameters():   # a smooth ramp along every axis
                p.copy_(torch.linspace(-1, 1, p.shape[0])[(...,) + (None,) * (p.dim() - 1)]
                        .expand_as(p))
        student = vm_student(scene, teacher, res_scale=0.5)
        x = (torch.rand(500, 3) * 2 - 1) * torch.tensor(teacher.config["box"])
        with torch.no_grad():
            err = (student.grid(x) - teacher_features(teacher, x)).abs().max()
            spread = teacher_features(teacher, x).std()
        assert err < 0.05 * spread

    def test_gradients_reach_every_table_and_the_mlp(self):
        scene = ndc_scene()
        student = vm_student(scene, textured_teacher(scene)).train()
        o, d = parity_rays(scene, 64)
        out = student(torch.from_numpy(o), torch.from_numpy(d), jitter=True)
        out["rgb"].sum().backward()
        for name, p in student.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert student.grid.app.planes[0].grad.abs().sum() > 0
        assert student.grid.density.lines[0].grad.abs().sum() > 0

    def test_frozen_grid_keeps_the_teachers_tables(self):
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        student = vm_student(scene, teacher, grid_lr_scale=0.0).train()
        groups = student.parameter_groups()
        assert len(groups) == 1   # the MLP only
        grid_ids = {id(p) for p in student.grid.parameters()}
        assert not grid_ids & {id(p) for p in groups[0]["params"]}
        opt = torch.optim.Adam(groups, lr=1e-2)
        o, d = parity_rays(scene, 64)
        student(torch.from_numpy(o), torch.from_numpy(d))["rgb"].sum().backward()
        opt.step()
        assert all(p.grad is None for p in student.grid.parameters())
        x = (torch.rand(100, 3) * 2 - 1) * torch.tensor(teacher.config["box"])
        with torch.no_grad():
            assert torch.allclose(student.grid(x), teacher_features(teacher, x), atol=1e-5)

    def test_gradient_of_the_lookup_matches_autograd_of_gather(self):
        # The training lookup (embedding_bag with its own backward) against plain indexing.
        scene = ndc_scene()
        grid = vm_student(scene, textured_teacher(scene)).grid
        x = (torch.rand(200, 3) * 2 - 1) * torch.tensor([1.6, 1.6, 1.0])
        weight = torch.randn(1 + TINY_GRID["app_dim"], 200)
        (grid(x) * weight).sum().backward()
        ours = [p.grad.clone() for p in grid.parameters()]
        grid.zero_grad()

        def gather_rows(table, ind, w):
            return (table[ind] * w[..., None]).sum(1)

        from nerdf.train import grid_teacher
        original = grid_teacher.weighted_rows
        grid_teacher.weighted_rows = gather_rows
        try:
            (grid(x) * weight).sum().backward()
        finally:
            grid_teacher.weighted_rows = original
        for a, p in zip(ours, grid.parameters()):
            assert torch.allclose(a, p.grad, atol=1e-4)


class TestComposited:
    """vm features "composited": the path points composited along the ray as the teacher does."""

    def test_ray_features_are_the_teachers_composite(self):
        from nerdf.train import compositing as comp
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        vm = vm_config_from_teacher(teacher, features="composited")
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm}), scene)
        init_from_teacher(student.grid, teacher)
        n = TINY["n_points"]
        assert student.grid.ray_channels(n) == TINY_GRID["app_dim"] + 2 + n
        o, d = parity_rays(scene, 40)
        o, d = torch.from_numpy(o), torch.from_numpy(d)
        with torch.no_grad():
            feats, o_s, d_s = student.encode(o, d)
            assert feats.shape == (40, student.in_dim())
            s_pts = (torch.arange(n) + 0.5) / n
            pts = o_s[None] + s_pts[:, None, None] * d_s[None]                 # [N, R, 3]
            want = teacher_features(teacher, pts.reshape(-1, 3)).reshape(-1, n, 40)  # [1+A,N,R]
            sigma = torch.expm1(want[0]).t()                                   # [R, N]
            w = comp.compositing_weights(sigma, d_s.norm(dim=-1, keepdim=True) / n)
            colour = (w[..., None] * want[1:].permute(2, 1, 0)).sum(1)
            got = feats[:, -(TINY_GRID["app_dim"] + 2 + n):]
            assert torch.allclose(got[:, :TINY_GRID["app_dim"]], colour, atol=1e-4)
            assert torch.allclose(got[:, TINY_GRID["app_dim"]], w.sum(-1), atol=1e-5)
            assert torch.allclose(got[:, -n:], want[0].t(), atol=1e-5)

    def test_surface_reads_appearance_at_the_expected_surface(self):
        from nerdf.train import compositing as comp
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm_config_from_teacher(
                                               teacher, features="surface", surface_points=1)}),
                          scene)
        init_from_teacher(student.grid, teacher)
        n, a = TINY["n_points"], TINY_GRID["app_dim"]
        o, d = parity_rays(scene, 30)
        with torch.no_grad():
            feats, o_s, d_s = student.encode(torch.from_numpy(o), torch.from_numpy(d))
            s_pts = ((torch.arange(n) + 0.5) / n).expand(30, n)
            pts = o_s[None] + s_pts.t()[:, :, None] * d_s[None]
            sigma = torch.expm1(teacher_features(teacher, pts.reshape(-1, 3))[0]).reshape(n, 30).t()
            w = comp.compositing_weights(sigma, d_s.norm(dim=-1, keepdim=True) / n)
            s_star = ((w * s_pts).sum(-1) / (w.sum(-1) + 1e-6)).clamp(0, 1)
            app = teacher_features(teacher, o_s + s_star[:, None] * d_s)[1:].t()
            got = feats[:, -(a + 2 + n):]
            assert torch.allclose(got[:, :a], app, atol=1e-4)
            assert torch.allclose(got[:, a + 1], s_star, atol=1e-5)

    def test_all_points_coloured_is_the_teachers_composite(self):
        # k = N: the prior is the teacher's own render at the N path points (every point's
        # colour-head output composited with the density's weights over the background);
        # the features' appearance is the weight-averaged appearance.
        from nerdf.train import compositing as comp
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        n, a = TINY["n_points"], TINY_GRID["app_dim"]
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm_config_from_teacher(
                                               teacher, features="surface", surface_points=n)}),
                          scene)
        init_from_teacher(student.grid, teacher)
        o, d = (torch.from_numpy(x) for x in parity_rays(scene, 40))
        with torch.no_grad():
            feats, o_s, d_s, prior = student.encode_with_prior(o, d)
            s_pts = ((torch.arange(n) + 0.5) / n).expand(40, n)
            pts = (o_s[None] + s_pts.t()[:, :, None] * d_s[None]).transpose(0, 1)   # [R, N, 3]
            grid = student.grid
            sigma = grid.sigma_at(pts.reshape(-1, 3)).reshape(40, n)
            w = comp.compositing_weights(sigma, d_s.norm(dim=-1, keepdim=True) / n)
            app = grid.app_at(pts.reshape(-1, 3))
            dirs = (d / d.norm(dim=-1, keepdim=True))[:, None].expand(-1, n, -1).reshape(-1, 3)
            colour = torch.sigmoid(grid.colour_logits(app, dirs)).reshape(40, n, 3)
            opacity = w.sum(-1, keepdim=True)
            want = (w[..., None] * colour).sum(1) + (1 - opacity) * student.background
            mean_app = (w[..., None] * app.reshape(40, n, a)).sum(1) / (opacity + 1e-6)
        assert opacity.min() > 0.05 and want.std() > 0.01   # the rays do see the field
        assert torch.allclose(torch.sigmoid(prior), want, atol=1e-4)
        assert torch.allclose(feats[:, -(a + 2 + n):][:, :a], mean_app, atol=1e-4)

    def test_surface_points_below_one_refused(self):
        with pytest.raises(ValueError, match="--vm-surface-points"):
            vm_config_from_teacher(textured_teacher(ndc_scene()), features="surface",
                                   surface_points=0)

    @pytest.mark.parametrize("head", ["rgb", "fourier"])
    def test_untrained_surface_student_renders_the_teachers_colour(self, head):
        # The colour prior: before any step, the student's colour is the teacher's colour head
        # at the expected surface (NeLF directly; NeRDF through opaque constant series).
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        torch.manual_seed(0)
        student = Student(StudentConfig(**{**TINY, "head": head, "grid": "vm",
                                           "encoding": "origin,direction",
                                           "vm": vm_config_from_teacher(teacher,
                                                                        features="surface")}),
                          scene)
        init_from_teacher(student.grid, teacher)
        student.eval()
        o, d = (torch.from_numpy(a) for a in parity_rays(scene, 50))
        with torch.no_grad():
            _, _, _, prior = student.encode_with_prior(o, d)
            want = torch.sigmoid(prior)
            out = student(o, d)
        assert prior.shape == (50, 3) and want.std() > 0.01
        tol = 0.02 if head == "rgb" else 0.05   # NeRDF: opacity ~0.99 over a black background
        assert (out["rgb"] - want).abs().max() < tol
        if head == "fourier":
            assert out["opacity"].min() > 0.95

    def test_surface_needs_an_mlp_colour_head(self):
        teacher = GridTeacher({**TINY_GRID, "head": "sh", "app_dim": 27}, ndc_scene())
        with pytest.raises(ValueError, match="colour head"):
            vm_config_from_teacher(teacher, features="surface")

    @pytest.mark.parametrize("features,k", [("composited", 1), ("surface", 1), ("surface", 3)])
    def test_export_parity(self, tmp_path, features, k):
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        torch.manual_seed(0)
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm_config_from_teacher(
                                               teacher, features=features, surface_points=k)}),
                          scene)
        init_from_teacher(student.grid, teacher)
        report = ox.export_student(student.eval(), tmp_path / "c.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL

    def test_unknown_features_refused(self):
        with pytest.raises(ValueError, match="--vm-features"):
            vm_config_from_teacher(textured_teacher(ndc_scene()), features="hash")


class TestDensityVolume:
    """The density baked on a dense lattice (--vm-density-volume)."""

    def test_lattice_at_the_teachers_resolution_is_the_teachers_density(self):
        # Trilinear interpolation of a plane x line product at the VM's own nodes is the VM's
        # bilinear x linear interpolation: the same density to float rounding.
        teacher = textured_teacher(ndc_scene())
        grid = TeacherFieldGrid(vm_config_from_teacher(teacher, features="points",
                                                       density_volume=1.0))
        init_from_teacher(grid, teacher)
        assert grid.density.res == TINY_GRID["res_final"]
        x = (2 * torch.rand(500, 3, generator=torch.Generator().manual_seed(4)) - 1) \
            * torch.tensor(teacher.config["box"])
        with torch.no_grad():
            want = torch.expm1(teacher_features(teacher, x)[0])
            got = grid.sigma_at(x)
        assert want.std() > 0.1
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)

    def test_coarser_lattice_is_close_and_smaller(self):
        teacher = textured_teacher(ndc_scene())
        full = TeacherFieldGrid(vm_config_from_teacher(teacher, features="points",
                                                       density_volume=1.0))
        half = TeacherFieldGrid(vm_config_from_teacher(teacher, features="points",
                                                       density_volume=0.5))
        assert half.density.res == [6, 5, 4]
        assert half.table_bytes() < full.table_bytes()

    def test_export_parity(self, tmp_path):
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        torch.manual_seed(0)
        vm = vm_config_from_teacher(teacher, features="surface", surface_points=2,
                                    density_volume=1.0)
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm}), scene)
        init_from_teacher(student.grid, teacher)
        report = ox.export_student(student.eval(), tmp_path / "v.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL

    def test_baked_at_export_answers_as_before_and_reloads(self, tmp_path):
        """nerdf-export --density-lattice: the trained student's own VM density, baked; the
        graph's metadata and a checkpoint of the baked student say so."""
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        torch.manual_seed(0)
        vm = vm_config_from_teacher(teacher, features="surface", surface_points=2)
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm}), scene).eval()
        init_from_teacher(student.grid, teacher)
        o, d = parity_rays(scene, 400, seed=3)
        o, d = torch.from_numpy(o), torch.from_numpy(d)
        with torch.no_grad():
            before = student(o, d)
            assert bake_density_lattice(student)
            after = student(o, d)
        assert isinstance(student.grid.density, DensityVolume)
        assert student.config.vm["density_volume"] == TINY_GRID["res_final"]
        for key in ("rgb", "depth"):
            torch.testing.assert_close(after[key], before[key], atol=1e-4, rtol=1e-4)
        assert not bake_density_lattice(student)          # a lattice already: nothing to bake
        assert ox.export_student(student, tmp_path / "l0.onnx", bench=False)["density_lattice"] \
            is False
        report = ox.export_student(student, tmp_path / "l.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL
        meta = NerdfModel.open(tmp_path / "l.onnx").metadata
        assert meta["model"]["vm"]["density_volume"] == TINY_GRID["res_final"]
        assert meta["flops_per_ray"] == student.flops_per_ray()

    @pytest.mark.parametrize("mode", ["auto", "off"])
    def test_export_bakes_by_default_on_a_copy(self, tmp_path, mode):
        scene = ndc_scene()
        student = vm_student(scene, textured_teacher(scene))
        report = ox.export_student(student, tmp_path / "m.onnx", bench=False,
                                   density_lattice=mode)
        assert report["density_lattice"] is (mode == "auto")
        assert report["parity_max_abs"] <= PARITY_TOL
        assert not isinstance(student.grid.density, DensityVolume)   # the caller's is untouched
        volume = NerdfModel.open(tmp_path / "m.onnx").metadata["model"]["vm"].get("density_volume")
        assert (volume == TINY_GRID["res_final"]) if mode == "auto" else volume is None

    def test_export_cli_refuses_a_lattice_for_a_student_without_vm_tables(self, tmp_path,
                                                                           capsys):
        path = write_checkpoint(tmp_path / "plain.pt", make_student(ndc_scene()))
        code = export_main([str(path), "--density-lattice", "on", "--no-bench",
                            "-o", str(tmp_path / "x.onnx")])
        err = capsys.readouterr().err
        assert code == 2 and "--density-lattice" in err and "plain.pt" in err
        assert "Traceback" not in err and not (tmp_path / "x.onnx").exists()

    @pytest.mark.parametrize("volume", [[4, 4], [1, 4, 4], [4.5, 4, 4], "big"])
    def test_bad_lattice_refused(self, volume):
        vm = vm_config_from_teacher(textured_teacher(ndc_scene()), features="points")
        with pytest.raises(ValueError, match="density_volume"):
            check_vm_config({**vm, "density_volume": volume})

    def test_bad_fraction_refused(self):
        with pytest.raises(ValueError, match="--vm-density-volume"):
            vm_config_from_teacher(textured_teacher(ndc_scene()), density_volume=1.5)


def _integral_of(sigma, res_xy=(6, 5), segments=4, inv_box_z=1.0, z_nodes=9
                 ) -> DensityIntegral:
    """A DensityIntegral baked from ``sigma(u [P, 3]) -> [P]``."""
    integral = DensityIntegral(list(res_xy), segments)
    integral.bake(sigma, inv_box_z, z_nodes)
    return integral


def _ndc_rays(n: int, drift: float = 0.0):
    """n NDC rays (o_z = -1, d_z = 2, as runtime.cameras.ndc_rays writes them), drifting by
    ``drift`` in x over the ray."""
    xy = 1.6 * torch.rand(n, 2, generator=torch.Generator().manual_seed(5)) - 0.8
    o = torch.cat([xy, torch.full((n, 1), -1.0)], -1)
    d = torch.tensor([[drift, 0.0, 2.0]]).expand(n, -1)
    return o, d


BOX = (1.0, 1.0, 1.0)     # inv_box: the model box is [-1, 1]^3


class TestDensityIntegral:
    """The density integrated over slabs of NDC depth (--vm-density integral): a ray's
    segments read from two tables."""

    def test_vm_density_on_the_nodes_is_its_value_there(self):
        # VMGrid.sum_on_xy_nodes (three matrix products) against forward() at every (x, y)
        # node, at heights on a node, between nodes and at the box's faces.
        from nerdf.train.grid_teacher import VMGrid

        grid = VMGrid([7, 5, 6], [3, 2, 2], 1.0, generator=torch.Generator().manual_seed(3))
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, 5), torch.linspace(-1, 1, 7),
                                indexing="ij")
        for u_z in (-1.0, -0.37, 0.2, 1.0):
            points = torch.stack([xx.reshape(-1), yy.reshape(-1),
                                  torch.full((35,), u_z)], -1)
            with torch.no_grad():
                expected = grid(points, sum_all=True).reshape(5, 7)
            torch.testing.assert_close(grid.sum_on_xy_nodes(u_z), expected, atol=1e-5,
                                       rtol=1e-5)

    def test_bake_on_the_nodes_matches_the_bake_by_points(self):
        # A vm student's integral baked through its density's node planes (fast) holds the
        # same tables as one baked by evaluating every point.
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        vm = vm_config_from_teacher(teacher, features="surface", density_integral=4)
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm}), scene).eval()
        init_from_teacher(student.grid, teacher)
        grid = student.grid
        fast = (grid.integral.log_d_table.clone(), grid.integral.z_table.clone())
        z_nodes = grid.density.lines[0].shape[0]
        grid.integral.bake(grid._sigma_in_box, grid.inv_box[2], z_nodes)
        torch.testing.assert_close(grid.integral.log_d_table, fast[0], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(grid.integral.z_table, fast[1], atol=1e-5, rtol=1e-5)
        assert float(fast[0].exp().max()) > 1e-3   # a density to integrate, not an empty box

    def test_linear_density_integrates_exactly(self):
        # sigma = 2.5 + z: trapezoids are exact for a linear density, whatever the number of
        # slabs; a ray along z carries int (2.5 + z) dz over [-1, 1] = 5 (|d| / |d_z| = 1).
        sigma = lambda u: 2.5 + u[:, 2]                               # noqa: E731
        o, d = _ndc_rays(7)
        for s_n in (1, 3, 8):
            tau, s_c = _integral_of(sigma, segments=s_n).segments(o, d, BOX)
            assert tau.shape == s_c.shape == (7, s_n)
            torch.testing.assert_close(tau.sum(-1), torch.full((7,), 5.0), atol=1e-4,
                                       rtol=1e-4)
        # Faint enough to let the light through, a rising density's light comes from past
        # each segment's middle, inside it.
        faint = lambda u: 0.01 * sigma(u)                              # noqa: E731
        tau, s_c = _integral_of(faint, segments=4).segments(o, d, BOX)
        middle = (torch.arange(4) + 0.5) / 4
        assert bool(((s_c > middle) & (s_c < middle + 0.125)).all())

    def test_silhouette_falls_within_a_texel(self):
        # An opaque half-space x < 0 (nodes 1/3 apart): at a node the slab reads that node's D;
        # between an opaque and an empty node log D is interpolated, so the opacity falls
        # within the texel: 5/8 of the way to the empty node D is under 5% of the opaque one's
        # (interpolating D itself would keep 3/8 of it).
        integral = _integral_of(lambda u: 1000.0 * (u[:, 0] < -1e-3).float(), res_xy=(7, 5),
                                segments=1)
        xs = torch.tensor([-1 / 3, -1 / 6 + 1 / 24, 0.0])
        o = torch.stack([xs, torch.zeros(3), -torch.ones(3)], -1)
        d = torch.tensor([[0.0, 0.0, 2.0]]).expand(3, -1)
        tau, _ = integral.segments(o, d, BOX)
        assert float(tau[0, 0]) == pytest.approx(MAX_SLAB_DEPTH, rel=1e-4)
        assert float(tau[2, 0]) < 1e-6
        assert 0.0 < float(tau[1, 0]) < 0.05 * MAX_SLAB_DEPTH

    def test_light_comes_from_the_front_sheet(self):
        # Two thin sheets in one slab, the front one opaque: the slab's light comes from the
        # front one (the mean of the density would sit halfway between them).
        sheet = lambda u, z, k: k * torch.exp(-((u[:, 2] - z) / 0.003) ** 2)  # noqa: E731
        both = lambda u: sheet(u, -0.4, 5000.0) + sheet(u, -0.1, 5000.0)    # noqa: E731
        tau, s_c = _integral_of(both, segments=2, z_nodes=1001).segments(*_ndc_rays(3), BOX)
        front = (-0.4 + 1) / 2                  # the mean of the density: s = 0.375
        assert float((s_c[:, 0] - front).abs().max()) < 0.004

    def test_thin_surface_between_samples_is_not_missed(self):
        # A density peaked at z = -0.5 (s = 1/4 on NDC rays), between the centres of the
        # segments of 2 slabs (s = 1/4 is a centre, so 4 slabs: centres 1/8, 3/8, ...), narrow
        # against the slab: point samples at the centres see almost nothing, the integral sees
        # its whole area, and its centroid is the peak.
        peak = lambda u: 400.0 * torch.exp(-((u[:, 2] + 0.5) / 0.01) ** 2)   # noqa: E731
        area = 400.0 * 0.01 * math.sqrt(math.pi)
        integral = _integral_of(peak, segments=4, z_nodes=201)
        o, d = _ndc_rays(5)
        tau, s_c = integral.segments(o, d, BOX)
        # the peak sits on the edge between slabs 0 and 1 (z = -0.5): half in each
        torch.testing.assert_close(tau[:, :2].sum(-1), torch.full((5,), area), rtol=1e-2,
                                   atol=1e-3)
        assert float(tau[:, 2:].max()) < 1e-6
        assert float((s_c[:, 0] - 0.25).abs().max()) < 0.01
        centres = (torch.arange(4) + 0.5) / 4
        points = o[:, None] + centres[None, :, None] * d[:, None]
        assert float(peak(points.reshape(-1, 3)).max()) < 1e-3 * area

    def test_slanted_ray_is_close_to_a_fine_sum_along_it(self):
        # A smooth density and rays drifting in x: the staircase of z-parallel pieces agrees
        # with a fine Riemann sum along the true ray.
        sigma = lambda u: 1 + torch.sin(3 * u[:, 0]) * torch.cos(2 * u[:, 2])  # noqa: E731
        integral = _integral_of(sigma, res_xy=(41, 5), segments=16, z_nodes=41)
        o, d = _ndc_rays(4, drift=0.3)
        tau, _ = integral.segments(o, d, BOX)
        s = (torch.arange(4000) + 0.5) / 4000
        pts = o[:, None] + s[None, :, None] * d[:, None]
        exact = sigma(pts.reshape(-1, 3)).reshape(4, -1).mean(-1) * d.norm(dim=-1)
        assert float(((tau.sum(-1) - exact).abs() / exact).max()) < 0.01

    def test_opaque_matter_is_held_and_finite(self):
        integral = _integral_of(lambda u: torch.full_like(u[:, 0], 1e6))
        assert float(integral.slab_depths().max()) <= MAX_SLAB_DEPTH * (1 + 1e-6)
        assert torch.isfinite(integral.log_d_table).all()
        assert torch.isfinite(integral.z_table).all()
        o, d = _ndc_rays(3)
        tau, s_c = integral.segments(o, d, BOX)
        assert float(torch.exp(-tau.sum(-1)).max()) < 1e-12     # nothing passes
        # all the light from each slab's front face
        torch.testing.assert_close(s_c, (torch.arange(4) / 4).expand(3, -1), atol=1e-3,
                                   rtol=0)

    def test_empty_space_reads_the_segment_middles(self):
        tau, s_c = _integral_of(lambda u: torch.zeros_like(u[:, 0])).segments(*_ndc_rays(2),
                                                                               BOX)
        assert float(tau.abs().max()) == 0.0
        torch.testing.assert_close(s_c, ((torch.arange(4) + 0.5) / 4).expand(2, -1))

    def test_student_exports_with_parity_and_reloads(self, tmp_path):
        scene = ndc_scene()
        teacher = textured_teacher(scene)
        torch.manual_seed(0)
        vm = vm_config_from_teacher(teacher, features="surface", surface_points=2,
                                    density_integral=TINY["n_points"])
        student = Student(StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                           "vm": vm}), scene).eval()
        init_from_teacher(student.grid, teacher)
        assert student.grid.integral.slab_depths().max() > 0
        report = ox.export_student(student, tmp_path / "i.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL
        assert report["density_lattice"] is False        # no point density to bake
        # The integral's buffers travel as initializers (not Constant nodes), so --tables sees
        # them: fp16 halves them.
        import onnx

        from nerdf.export.tables import table_initializers
        graph = onnx.load(str(tmp_path / "i.onnx"))
        slab_values = TINY["n_points"] * vm["res"][0] * vm["res"][1]
        tables = table_initializers(graph)
        assert sum(int(np.prod(t.dims)) == slab_values for t in tables.values()) == 2
        assert "constants_as_initializers" in report["graph_passes"]
        half = ox.export_student(student, tmp_path / "h.onnx", bench=False, tables="fp16")
        fp16 = half["tables"]["tried"]["fp16"]
        assert fp16["bytes_after"] * 2 == fp16["bytes_before"] >= 2 * 4 * slab_values
        path = write_checkpoint(tmp_path / "i.pt", student)
        saved = torch.load(path, weights_only=True)["state_dict"]
        assert saved and not any("integral" in k for k in saved)   # rebuilt, not stored
        again, _ = load_student(path)
        torch.testing.assert_close(again.grid.integral.log_d_table,
                                   student.grid.integral.log_d_table)
        torch.testing.assert_close(again.grid.integral.z_table, student.grid.integral.z_table)
        o, d = parity_rays(scene, 64, seed=2)
        with torch.no_grad():
            a = student(torch.from_numpy(o), torch.from_numpy(d))["rgb"]
            b = again(torch.from_numpy(o), torch.from_numpy(d))["rgb"]
        torch.testing.assert_close(a, b)

    def test_size_search_encodings_keep_one_segment_a_point(self):
        """--search-encoding's cheaper encodings change the path points; the density integral's
        segments follow them, so every candidate is a valid student."""
        from nerdf.app.choose_size import with_encoding
        from nerdf.train.size_search import encoding_ladder
        vm = vm_config_from_teacher(textured_teacher(ndc_scene()),
                                    density_integral=TINY["n_points"])
        cfg = StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction", "vm": vm})
        ladder = encoding_ladder(cfg.n_points, cfg.pe_freqs)
        assert len({enc.n_points for enc in ladder}) > 1
        for enc in ladder:
            c = with_encoding(cfg, enc)
            assert c.vm["density_integral"] == c.n_points == enc.n_points
            Student(c, ndc_scene())                      # a valid student of that encoding
        plain = StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                                 "vm": vm_config_from_teacher(textured_teacher(ndc_scene()))})
        assert with_encoding(plain, ladder[-1]).vm == plain.vm

    def test_segments_must_match_the_path_points(self):
        vm = vm_config_from_teacher(textured_teacher(ndc_scene()), density_integral=5)
        with pytest.raises(ValueError, match="density_integral"):
            StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction", "vm": vm})

    @pytest.mark.parametrize("kwargs", [{"features": "points"}, {"features": "composited"},
                                        {"density_volume": 1.0}])
    def test_integral_needs_surface_features_without_a_lattice(self, kwargs):
        with pytest.raises(ValueError, match="integral"):
            vm_config_from_teacher(textured_teacher(ndc_scene()), density_integral=8,
                                   **{"features": "surface", **kwargs})

    def test_integral_needs_a_forward_facing_capture(self):
        from helpers.scene_infos import bounded_scene
        from nerdf.train.teacher_features import vm_config_for_capture
        teacher = textured_teacher(bounded_scene())
        with pytest.raises(ValueError, match="forward-facing"):
            vm_config_for_capture(teacher, "bounded", 64, 48, density_integral=8)

    def test_the_default_on_forward_facing_captures(self):
        """Every command's default vm student: the integral where rays are NDC, else points."""
        vm, n_points = default_vm_student(textured_teacher(ndc_scene()), "ndc", 64, 48)
        assert vm["density_integral"] == n_points == DEFAULT_INTEGRAL_SEGMENTS
        assert vm["features"] == "surface" and vm["density_volume"] is None
        cfg = StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction", "vm": vm,
                               "n_points": n_points})
        assert Student(cfg, ndc_scene()).grid.integral is not None

    def test_point_samples_elsewhere(self):
        from helpers.scene_infos import bounded_scene
        vm, n_points = default_vm_student(textured_teacher(bounded_scene()), "bounded", 64, 48)
        assert vm["density_integral"] is None and n_points == DEFAULT_VM_POINT_SAMPLES

    @pytest.mark.parametrize("value", ["yes", True, 0, 2.5])
    def test_bad_value_refused(self, value):
        vm = vm_config_from_teacher(textured_teacher(ndc_scene()))
        with pytest.raises(ValueError, match="density_integral"):
            check_vm_config({**vm, "density_integral": value})


class TestExceptions:
    """What cannot be copied is refused with a message naming the cause."""

    def test_non_grid_teacher_refused(self, tiny_forward):
        _, analytic = tiny_forward
        with pytest.raises(ValueError, match="grid teacher"):
            vm_config_from_teacher(analytic)

    def test_config_without_vm_refused(self):
        with pytest.raises(ValueError, match="vm config"):
            StudentConfig(**TINY, grid="vm")
        with pytest.raises(ValueError, match="missing"):
            StudentConfig(**TINY, grid="vm", vm={"res": [4, 4, 4]})

    @pytest.mark.parametrize("scale", [0.0, 1.5, -1])
    def test_bad_scale_refused(self, scale):
        with pytest.raises(ValueError, match="--vm-scale"):
            vm_config_from_teacher(textured_teacher(ndc_scene()), scale)


class TestRoundTrip:
    """Export parity and the checkpoint: the copied grid travels in one graph."""

    @pytest.mark.parametrize("head", ["fourier", "rgb"])
    def test_export_parity(self, tmp_path, head):
        scene = ndc_scene()
        student = vm_student(scene, textured_teacher(scene), head=head)
        report = ox.export_student(student, tmp_path / "scene.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL
        ops = op_histogram(__import__("onnx").load(str(tmp_path / "scene.onnx")))
        assert ops.get("Gather", 0) > 0 and "Loop" not in ops

    def test_checkpoint_round_trip(self, tmp_path):
        from helpers.students import write_checkpoint
        scene = ndc_scene()
        student = vm_student(scene, textured_teacher(scene))
        path = write_checkpoint(tmp_path / "s.pt", student)
        again, _ = load_student(path)
        o, d = parity_rays(scene, 32)
        with torch.no_grad():
            a = student(torch.from_numpy(o), torch.from_numpy(d))["rgb"]
            b = again(torch.from_numpy(o), torch.from_numpy(d))["rgb"]
        assert torch.equal(a, b)
        assert again.config.vm == student.config.vm


def _student_on_tiny_forward(tmp_path, tiny_forward, scene_cache, *flags) -> tuple:
    """(exit code, teacher): nerdf-train student --grid vm from a saved textured grid teacher of
    the tiny built-in forward scene, with ``flags`` added."""
    dataset, _ = tiny_forward
    teacher = textured_teacher(dataset.scene)
    save_checkpoint(tmp_path / "t.pt", build_checkpoint(
        "teacher", dict(teacher.config), dataset.scene.to_dict(), teacher.state_dict()))
    size = f"{SCENE_TINY['width']}x{SCENE_TINY['height']}"
    code = train_main(["student", "--teacher", str(tmp_path / "t.pt"), "--data",
                       "builtin:forward", "--cache", str(scene_cache), "--scene-views",
                       str(SCENE_TINY["n_views"]), "--scene-size", size, "--grid", "vm",
                       *flags, "-o", str(tmp_path / "s.pt")])
    return code, teacher


@pytest.mark.slow  # trains and exports: 27 s
class TestCommandLine:
    """nerdf-train student --grid vm copies a teacher checkpoint; nerdf-export ships it."""

    def test_train_and_export(self, tmp_path, tiny_forward, scene_cache, capsys):
        code, teacher = _student_on_tiny_forward(
            tmp_path, tiny_forward, scene_cache, "--depth", "2", "--width", "32", "--K", "4",
            "--samples", "16", "--steps", "3", "--batch", "64", "--quiet", "--eval-every", "0")
        assert code == 0, capsys.readouterr().err
        student, ckpt = load_student(tmp_path / "s.pt")
        assert student.config.grid == "vm" and student.config.vm["res"] == TINY_GRID["res_final"]
        # A forward-facing capture: the integrated density is the default.
        assert student.config.vm["density_integral"] == DEFAULT_INTEGRAL_SEGMENTS
        assert student.config.n_points == DEFAULT_INTEGRAL_SEGMENTS
        assert student.config.grid_lr_scale == 0.0   # the teacher's tables as they are
        metrics = json.loads((tmp_path / "s.pt.metrics.json").read_text())
        held = metrics["held_out"]   # the student's geometry against its teacher's, per view too
        assert np.isfinite(held["disparity_error_vs_teacher"])
        assert np.isfinite(held["depth_abs_rel_vs_teacher"])
        assert "disparity_error_vs_teacher" in metrics["per_view"][0]
        for who in ("student", "teacher"):   # how each spends its weights along rays
            stats = metrics["weights"][who]
            assert 0 <= stats["opacity"] <= 1 + 1e-5 and 1 <= stats["effective_samples"] <= 64
        # Frozen by default: the tables are the teacher's after training.
        x = (torch.rand(300, 3) * 2 - 1) * torch.tensor(teacher.config["box"])
        with torch.no_grad():
            drift = (student.grid(x) - teacher_features(teacher, x)).abs().max()
        assert drift < 1e-5
        from nerdf.export.cli import main as export_main
        assert export_main([str(tmp_path / "s.pt"), "-o", str(tmp_path / "s.onnx")]) == 0
        assert (tmp_path / "s.onnx").exists()

    def test_integrated_density_trains_and_exports(self, tmp_path, tiny_forward, scene_cache,
                                                   capsys):
        code, _ = _student_on_tiny_forward(
            tmp_path, tiny_forward, scene_cache, "--vm-density", "integral", "--points", "12",
            "--depth", "2", "--width", "32", "--K", "4", "--samples", "16", "--steps", "2",
            "--batch", "64", "--quiet", "--eval-every", "0")
        assert code == 0, capsys.readouterr().err
        student, _ = load_student(tmp_path / "s.pt")
        assert student.config.vm["density_integral"] == 12 == student.config.n_points
        assert student.grid.integral is not None and student.grid.integral.slab_depths().max() > 0
        from nerdf.export.cli import main as export_main
        assert export_main([str(tmp_path / "s.pt"), "-o", str(tmp_path / "s.onnx"),
                            "--no-bench"]) == 0
        meta = NerdfModel.open(tmp_path / "s.onnx").metadata
        assert meta["model"]["vm"]["density_integral"] == 12

    def test_point_samples_on_request(self, tmp_path, tiny_forward, scene_cache, capsys):
        code, _ = _student_on_tiny_forward(
            tmp_path, tiny_forward, scene_cache, "--vm-density", "points", "--depth", "2",
            "--width", "32", "--K", "4", "--samples", "16", "--steps", "1", "--batch", "64",
            "--quiet", "--eval-every", "0")
        assert code == 0, capsys.readouterr().err
        student, _ = load_student(tmp_path / "s.pt")
        assert student.config.vm["density_integral"] is None and student.grid.integral is None
        assert student.config.n_points == DEFAULT_VM_POINT_SAMPLES

    def test_integrated_density_needs_the_vm_grid(self, tmp_path, capsys):
        code = train_main(["student", "--scene", "builtin:forward", "--grid", "planes",
                           "--vm-density", "integral", "--steps", "1",
                           "-o", str(tmp_path / "p.pt")])
        err = capsys.readouterr().err
        assert code == 2 and "--vm-density" in err and "Traceback" not in err
        assert not (tmp_path / "p.pt").exists()

    def test_bad_vm_scale_refused(self, tmp_path, tiny_forward, scene_cache, capsys):
        for bad in ("big", "0", "2"):
            code, _ = _student_on_tiny_forward(tmp_path, tiny_forward, scene_cache,
                                               "--vm-scale", bad, "--steps", "1")
            assert code == 2
            assert "--vm-scale" in capsys.readouterr().err
        assert not (tmp_path / "s.pt").exists()

    def test_analytic_teacher_refused(self, tmp_path, capsys):
        code = train_main(["student", "--scene", "builtin:forward", "--grid", "vm", "--steps", "1",
                           "-o", str(tmp_path / "s.pt")])
        assert code == 2
        assert "grid teacher" in capsys.readouterr().err
        assert not (tmp_path / "s.pt").exists()


class TestDepthAgainstTeacher:
    """train.evaluation.depth_errors: the depth measure on captures without ground truth."""

    def test_identical_maps_score_zero_and_known_offsets(self):
        from nerdf.train.evaluation import depth_errors
        ref = np.full((4, 5), 2.0, np.float32)
        assert depth_errors(ref, ref, near=1.0) == {"abs_rel": 0.0, "disparity_mae": 0.0}
        err = depth_errors(np.full_like(ref, 4.0), ref, near=1.0)
        assert err["abs_rel"] == pytest.approx(1.0) and err["disparity_mae"] == pytest.approx(0.25)

    def test_invalid_reference_pixels_skipped(self):
        from nerdf.train.evaluation import depth_errors
        ref = np.array([[2.0, np.inf, 0.0, np.nan]], np.float32)
        err = depth_errors(np.full_like(ref, 2.0), ref, near=1.0)
        assert err == {"abs_rel": 0.0, "disparity_mae": 0.0}
        assert np.isnan(depth_errors(ref[:, 1:], ref[:, 1:], 1.0)["abs_rel"])


class TestWeightStatistics:
    """train.evaluation.weight_statistics: surfaces against fog."""

    def test_one_hot_uniform_and_empty(self):
        from nerdf.train.evaluation import weight_statistics
        one_hot = torch.zeros(5, 16)
        one_hot[:, 3] = 0.9
        stats = weight_statistics(one_hot)
        assert stats["opacity"] == pytest.approx(0.9) and stats["peak"] == pytest.approx(1.0)
        assert stats["effective_samples"] == pytest.approx(1.0)
        fog = torch.full((5, 16), 1.0 / 16)
        assert weight_statistics(fog)["effective_samples"] == pytest.approx(16.0, rel=1e-4)
        assert weight_statistics(fog)["peak"] == pytest.approx(1.0 / 16)
        assert np.isnan(weight_statistics(torch.zeros(3, 8))["peak"])
