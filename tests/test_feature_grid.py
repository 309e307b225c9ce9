"""The tri-plane feature grid student (train/feature_grid.py): shapes, gradients, the border, the
own backward against torch's, ONNX export parity (fp32 and int8), checkpoints and old configs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from helpers.scene_infos import bounded_scene, ndc_scene
from helpers.students import TINY, write_checkpoint
from nerdf.app.cli_train import main as train_main
from nerdf.export import onnx_export as ox
from nerdf.export.parity import PARITY_TOL
from nerdf.export.rays import parity_rays
from nerdf.runtime.model import NerdfModel
from nerdf.train.checkpoint import CheckpointError
from nerdf.train.distill import load_student
from nerdf.train.feature_grid import (
    BOX,
    PLANE_AXES,
    TriPlaneGrid,
    gather_planes,
    gather_planes_summed,
    sample_planes,
)
from nerdf.train.student import Student, StudentConfig

GRID = dict(grid="planes", grid_res=4, grid_levels=2, grid_channels=3)


def grid_student(scene, seed: int = 0, **override) -> Student:
    torch.manual_seed(seed)
    student = Student(StudentConfig(**{**TINY, **GRID, **override}), scene).eval()
    with torch.no_grad():
        student.mlp.out.weight.mul_(8.0)  # outputs that vary (random init is nearly flat)
        for plane in student.grid.planes:
            plane.add_(torch.randn_like(plane))  # texture the planes too
    return student


class TestCardinality:
    """Plane shapes, feature width, params, FLOPs and parameter groups follow the config."""

    @pytest.mark.parametrize("combine", ["product", "sum"])
    def test_grid_shapes(self, combine):
        grid = TriPlaneGrid(4, 3, 5, BOX["ndc"], combine)
        assert grid.resolutions == [4, 8, 16] and grid.out_channels == 15
        assert [tuple(p.shape) for p in grid.planes] == [(3, 5, 4, 4), (3, 5, 8, 8), (3, 5, 16, 16)]
        assert grid(torch.randn(11, 3)).shape == (15, 11)

    def test_student_cardinality_params_and_flops(self):
        plain = Student(StudentConfig(**TINY), ndc_scene())
        student = Student(StudentConfig(**TINY, **GRID), ndc_scene())
        n, lc = TINY["n_points"], 2 * 3
        assert student.in_dim() == plain.in_dim() + n * lc
        assert student.mlp.inp.in_features == student.in_dim()
        o, d = parity_rays(student.scene, 9)
        features, _, _ = student.encode(torch.from_numpy(o), torch.from_numpy(d))
        assert features.shape == (9, student.in_dim())
        grid_params = 3 * 3 * (4 * 4 + 8 * 8)
        assert student.n_params() - plain.n_params() == grid_params + n * lc * TINY["width"]
        lookups = n * 2 * (3 * 4 * 3 + 2 * 3)
        assert student.flops_per_ray() - plain.flops_per_ray() == 2 * (n * lc * TINY["width"] + lookups)
        out = student(torch.from_numpy(o), torch.from_numpy(d))
        assert out["rgb"].shape == (9, 3) and torch.isfinite(out["rgb"]).all()

    def test_encoding_without_points_and_parameter_groups(self):
        student = Student(StudentConfig(**TINY, **GRID, encoding="origin,direction",
                                        grid_lr_scale=30.0), bounded_scene())
        assert student.in_dim() == 63 + 64 + TINY["n_points"] * 6
        groups = student.parameter_groups()
        assert [g["lr_scale"] for g in groups] == [1.0, 30.0]
        assert {id(p) for p in groups[1]["params"]} == {id(p) for p in student.grid.parameters()}
        every = [id(p) for g in groups for p in g["params"]]
        assert sorted(every) == sorted(id(p) for p in student.parameters())  # each exactly once
        plain = Student(StudentConfig(**TINY), bounded_scene())
        assert [g["lr_scale"] for g in plain.parameter_groups()] == [1.0]


class TestGradient:
    """Gradients reach the planes, and our backward matches torch's grid_sample backward."""

    def test_gradient_reaches_the_planes_and_matches_torch_backward(self):
        student = grid_student(ndc_scene())
        student.train()
        o, d = parity_rays(student.scene, 64, seed=2)
        out = student(torch.from_numpy(o), torch.from_numpy(d), jitter=True)
        out["rgb"].sum().backward()
        for plane in student.grid.planes:
            assert plane.grad is not None and plane.grad.abs().sum() > 0
        # Our backward (index_add_) against torch's grid_sample backward, inside and outside the box.
        torch.manual_seed(0)
        planes = torch.randn(3, 4, 5, 7, requires_grad=True)
        grid = torch.randn(3, 1, 300, 2)
        grid[:, :, :30] *= 40.0                       # far outside: border
        grid[:, :, 30:40] = 1.0                       # exactly on the last texel
        weight = torch.randn(3, 4, 300)
        (sample_planes(planes, grid) * weight).sum().backward()
        ours = planes.grad.clone()
        planes.grad = None
        ref = F.grid_sample(planes, grid, mode="bilinear", padding_mode="border", align_corners=True)
        (ref[:, :, 0] * weight).sum().backward()
        torch.testing.assert_close(ours, planes.grad, atol=1e-5, rtol=1e-5)


class TestBorder:
    """Points outside the box take the border value and outputs stay finite."""

    def test_points_outside_the_box_take_the_border_and_stay_finite(self):
        grid = TriPlaneGrid(4, 2, 3, BOX["bounded"], "sum")
        with torch.no_grad():
            for plane in grid.planes:
                plane.copy_(torch.randn_like(plane))
        far = torch.tensor([[50.0, 0.2, -0.3], [1e6, -1e6, 1e6], [-3.0, 2.0, 7.0]])
        edge = torch.clamp(far, -1.0, 1.0)
        torch.testing.assert_close(grid(far), grid(edge))
        assert torch.isfinite(grid(far)).all()
        student = grid_student(ndc_scene())
        o = torch.tensor([[0.0, 0.0, 0.0], [1e5, -1e5, 3.0]])
        d = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1e-9]])   # zero-length and grazing rays
        out = student(o, d)
        assert all(torch.isfinite(out[k]).all() for k in ("rgb", "depth", "opacity"))


class TestGatherLookup:
    """gather_planes (the exported lookup) is grid_sample's border + align_corners lookup."""

    def test_equals_grid_sample_inside_outside_and_on_the_last_texel(self):
        gen = torch.Generator().manual_seed(3)
        planes = torch.randn(3, 5, 7, 6, generator=gen)            # [B, C, h, w], h != w
        inside = 2 * torch.rand(3, 1, 200, 2, generator=gen) - 1
        edges = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [3.0, -7.0], [1e6, 0.5]])
        grid = torch.cat([inside, edges.expand(3, 1, -1, -1)], dim=2)
        want = F.grid_sample(planes, torch.clamp(grid, -1, 1), mode="bilinear",
                             padding_mode="border", align_corners=True)[:, :, 0]
        got = gather_planes(planes, grid)
        assert got.shape == (3, 5, 205)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


    def test_packed_taps_sum_the_three_planes_as_grid_sample_does(self):
        gen = torch.Generator().manual_seed(4)
        planes = torch.randn(3, 5, 7, 6, generator=gen)             # [3, C, h, w], h != w
        u = torch.cat([2 * torch.rand(300, 3, generator=gen) - 1,
                       torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [1.0, -1.0, 1.0]])])
        grid = torch.stack([torch.stack([u[:, a], u[:, b]], dim=-1) for a, b in PLANE_AXES])
        want = F.grid_sample(planes, grid[:, None], mode="bilinear", padding_mode="border",
                             align_corners=True)[:, :, 0].sum(0).t()      # [P, C]
        got = gather_planes_summed(planes, u)
        assert got.shape == (303, 5)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)

    @pytest.mark.parametrize("combine", ["sum", "product"])
    def test_point_major_is_forward_transposed(self, combine):
        grid = TriPlaneGrid(4, 2, 3, BOX["ndc"], combine=combine)
        points = torch.randn(50, 3)
        torch.testing.assert_close(grid.point_major(points), grid(points).t())


class TestExportParity:
    """The exported ONNX graph (fp32 and int8) matches the torch student."""

    @pytest.mark.parametrize("lookup", ["gather", "gridsample"])
    @pytest.mark.parametrize("scene_fn", [ndc_scene, bounded_scene], ids=["ndc", "bounded"])
    def test_export_parity_and_int8(self, tmp_path, scene_fn, lookup):
        student = grid_student(scene_fn(), seed=1, grid_combine="sum", encoding="origin,direction")
        student.grid.export_gridsample = lookup == "gridsample"
        path = tmp_path / "grid.onnx"
        report = ox.export_student(student, path, int8=True, bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL
        # One GridSample node per level, or none: the taps are Gathers.
        assert report["ops"].get("GridSample", 0) == (2 if lookup == "gridsample" else 0)
        assert report["int8"]["rgb_max_abs"] < 0.05
        model = NerdfModel.open(path)
        assert model.metadata["model"]["grid"] == "planes"
        assert model.metadata["flops_per_ray"] == student.flops_per_ray()
        assert model.metadata["params"] == student.n_params()
        o, d = parity_rays(student.scene, 300, seed=5)
        with torch.inference_mode():
            ref = student(torch.from_numpy(o), torch.from_numpy(d))["rgb"].numpy()
        np.testing.assert_allclose(model.render_rays(o, d)["rgb"], ref, atol=1e-4, rtol=0)


class TestCheckpointRoundTrip:
    """Grid students survive a checkpoint; old configs without grid keys still load."""

    def test_checkpoint_round_trip(self, tmp_path):
        student = grid_student(bounded_scene(), seed=2, grid_combine="product")
        path = write_checkpoint(tmp_path / "grid.pt", student)
        loaded, _ = load_student(path)
        assert loaded.config == student.config and loaded.grid is not None
        o, d = parity_rays(student.scene, 50)
        with torch.inference_mode():
            a = student(torch.from_numpy(o), torch.from_numpy(d))["rgb"]
            b = loaded(torch.from_numpy(o), torch.from_numpy(d))["rgb"]
        torch.testing.assert_close(a, b, atol=0, rtol=0)
        # A grid config whose planes are missing is refused as an invalid student, not half-loaded.
        plain = Student(StudentConfig(**TINY), bounded_scene())
        bad = write_checkpoint(tmp_path / "bad.pt", plain, model={"type": "student",
                                                                 **student.config.to_dict()})
        with pytest.raises(CheckpointError, match="valid student"):
            load_student(bad)

    def test_old_config_dicts_without_grid_keys_load_as_before(self, tmp_path):
        plain = Student(StudentConfig(**TINY), ndc_scene())
        old = {k: v for k, v in plain.config.to_dict().items() if not k.startswith("grid")}
        assert StudentConfig.from_dict(old) == plain.config and plain.config.grid == "none"
        path = write_checkpoint(tmp_path / "old.pt", plain, model={"type": "student", **old})
        loaded, _ = load_student(path)
        assert loaded.grid is None and loaded.in_dim() == plain.in_dim()
        assert [g["lr_scale"] for g in loaded.parameter_groups()] == [1.0]


class TestExceptions:
    """Bad grid flags and config values are refused, naming the option."""

    @pytest.mark.parametrize("flags, message", [
        (["--grid-res", "1"], "--grid-res"),
        (["--grid-levels", "0"], "--grid-levels"),
        (["--grid-channels", "0"], "--grid-channels"),
        (["--grid-lr-scale", "-2"], "--grid-lr-scale"),
        (["--grid-res", "1024", "--grid-levels", "3"], "--grid-levels"),
    ])
    def test_cli_rejects_bad_grid_flags(self, tmp_path, capsys, flags, message):
        code = train_main(["student", "--scene", "builtin:forward", "-o", str(tmp_path / "s.pt"),
                           "--steps", "1", "--grid", "planes", *flags])
        assert code != 0
        assert message in capsys.readouterr().err
        assert not (tmp_path / "s.pt").exists()

    @pytest.mark.parametrize("value", ["0", "-1"])
    def test_config_rejects_bad_grid_values(self, value):
        with pytest.raises(ValueError, match="grid_channels"):
            StudentConfig(**TINY, grid="planes", grid_channels=int(value))
        with pytest.raises(ValueError, match="student grid must be"):
            StudentConfig(**TINY, grid="hash")
