"""The NeRDF student and NeLF baseline: cardinality, ray-space twins, finiteness, gradients."""

import numpy as np
import pytest
import torch

from nerdf.runtime.cameras import ndc_rays
from nerdf.runtime.contract import SceneInfo
from nerdf.train.rayspace import RaySpace
from nerdf.train.student import Student, StudentConfig

NDC_SCENE = SceneInfo(kind="ndc", near=1.0, far=10.0, background=[1.0, 1.0, 1.0],
                      ndc={"width": 64, "height": 48, "focal": 50.0, "near": 1.0})
BOUNDED_SCENE = SceneInfo(kind="bounded", near=2.0, far=6.0, background=[0.0, 0.0, 0.0],
                          pos_scale=6.0)
TINY = StudentConfig(depth=2, width=32, n_fourier=4, n_points=4, n_samples=16)


def forward_rays(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g) * 0.1
    d = torch.randn(n, 3, generator=g) * 0.3
    d[:, 2] = -1.0
    return o, d


class TestCardinality:
    """Output shapes and ranges, the paper's default size, FLOP and parameter counts."""

    @pytest.mark.parametrize("head", ["fourier", "rgb"])
    @pytest.mark.parametrize("scene", [NDC_SCENE, BOUNDED_SCENE], ids=["ndc", "bounded"])
    def test_output_shapes_and_ranges(self, head, scene):
        model = Student(StudentConfig(**{**TINY.to_dict(), "head": head}), scene)
        out = model(*forward_rays(7))
        assert out["rgb"].shape == (7, 3) and out["depth"].shape == (7,) and out["opacity"].shape == (7,)
        assert ((out["rgb"] >= 0) & (out["rgb"] <= 1)).all()
        assert ((out["opacity"] >= 0) & (out["opacity"] <= 1 + 1e-6)).all()

    def test_paper_default_size(self):
        model = Student(StudentConfig(), NDC_SCENE)
        assert model.mlp.inp.in_features == 1135
        assert model.mlp.out.out_features == 96  # 8K with K = 12
        assert len(model.mlp.hidden) == 7

    def test_flops_per_ray_counts_the_mlp(self):
        model = Student(StudentConfig(), NDC_SCENE)
        mlp_macs = 1135 * 384 + 7 * 384 * 384 + 384 * 96
        assert model.flops_per_ray() >= 2 * mlp_macs
        assert model.n_params() == sum(p.numel() for p in model.parameters())


class TestRaySpaceTwins:
    """Torch ray space matches the numpy runtime: NDC rays, t(s), bounded depth."""

    def test_torch_ndc_matches_numpy_runtime_ndc(self):
        o, d = forward_rays(1000)
        o_np, d_np = ndc_rays(o.double().numpy(), d.double().numpy(), 64, 48, 50.0, 1.0)
        o_t, d_t = RaySpace(NDC_SCENE)(o.double(), d.double())
        assert np.abs(o_t.numpy() - o_np).max() < 1e-6
        assert np.abs(d_t.numpy() - d_np).max() < 1e-6

    def test_t_of_s_lands_on_the_ndc_point(self):
        """Points o + t(s) d, taken to NDC, are the model-space points o_s + s d_s."""
        o, d = forward_rays(50)
        o, d = o.double(), d.double()
        space = RaySpace(NDC_SCENE)
        s = torch.linspace(0.0, 0.95, 9, dtype=torch.float64)
        t = space.t_of_s(o, d, s)
        points = o[:, None] + t[..., None] * d[:, None]
        o_s, d_s = space(o, d)
        expected = o_s[:, None] + s[None, :, None] * d_s[:, None]
        ax, ay = space.ax, space.ay
        z = points[..., 2]
        ndc = torch.stack([ax * points[..., 0] / z, ay * points[..., 1] / z, 1 + 2 / z], -1)
        assert torch.allclose(ndc, expected, atol=1e-9)

    @pytest.mark.parametrize("scene", [NDC_SCENE, BOUNDED_SCENE], ids=["ndc", "bounded"])
    def test_model_point_inverts_t_of_s(self, scene):
        """model_point(o + t(s) d) is the model-space point o_s + s d_s (round trip)."""
        o, d = forward_rays(50)
        o, d = o.double(), d.double()
        space = RaySpace(scene)
        s = torch.linspace(0.0, 0.95, 9, dtype=torch.float64)
        t = space.t_of_s(o, d, s)
        points = (o[:, None] + t[..., None] * d[:, None]).reshape(-1, 3)
        o_s, d_s = space(o, d)
        expected = (o_s[:, None] + s[None, :, None] * d_s[:, None]).reshape(-1, 3)
        assert torch.allclose(space.model_point(points), expected, atol=1e-9)

    def test_model_point_is_finite_behind_and_at_the_camera(self):
        space = RaySpace(NDC_SCENE)
        p = space.model_point(torch.tensor([[0.0, 0.0, 0.0], [1.0, -1.0, 5.0], [1e30, 0.0, -1e-30]]))
        assert torch.isfinite(p).all()

    def test_bounded_depth_is_t_of_the_surface(self):
        """A delta of density at s gives depth near + s (far - near) along the unnormalised ray."""
        space = RaySpace(BOUNDED_SCENE)
        o, d = forward_rays(3)
        t = space.t_of_s(o, d, torch.tensor([0.0, 0.5, 1.0]))
        assert torch.allclose(t, torch.tensor([[2.0, 4.0, 6.0]]).expand(3, -1))


class TestOutputsStayFinite:
    """Grazing, backward, huge and tiny rays give finite outputs."""

    @pytest.mark.parametrize("scene", [NDC_SCENE, BOUNDED_SCENE], ids=["ndc", "bounded"])
    def test_finite_for_grazing_backward_and_huge_rays(self, scene):
        model = Student(TINY, scene)
        o = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1e6, -1e6, 1e6], [0.0, 0.0, -0.9999999],
                          [1e-12, 1e-12, 1e-12]])
        d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, -1.0], [0.0, 1.0, -1e-9],
                          [1e-12, 0.0, -1e-12]])
        out = model(o, d)
        for key in ("rgb", "depth", "opacity"):
            assert torch.isfinite(out[key]).all(), key


class TestDensity:
    """The decoded density is the one the renderer composites."""

    def test_density_at_matches_rendered_density(self):
        """The VDC decodes the same density the renderer composites (at the bin centres)."""
        model = Student(TINY, NDC_SCENE)
        o, d = forward_rays(5)
        out = model(o, d)
        s = model.render_s.expand(5, -1)
        sigma = model.density_at(out["coeffs"], s)
        from nerdf.train import compositing as comp
        values = comp.decode_series(out["coeffs"], model.render_basis)
        assert torch.allclose(sigma, comp.density_activation(values[:, 0], "softplus"), atol=1e-6)


class TestGradient:
    """Gradients reach every parameter and are finite."""

    def test_student_gradients_reach_every_parameter(self):
        model = Student(TINY, NDC_SCENE)
        out = model(*forward_rays(64), jitter=True, generator=torch.Generator().manual_seed(0))
        (out["rgb"].sum() + out["depth"].mean()).backward()
        for name, p in model.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name


class TestExceptions:
    """Bad student configs are refused, naming the field."""

    def test_config_validation(self):
        with pytest.raises(ValueError, match="head"):
            StudentConfig(head="mlp")
        with pytest.raises(ValueError, match="width"):
            StudentConfig(width=0)
