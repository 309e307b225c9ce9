"""Fourier radiance distribution and compositing: golden values, closed-form integrals, property
tests (constant colour stays constant, a delta gives one-hot weights, extreme densities stay
finite, Monte Carlo agrees with the closed form) and float64 gradient checks."""

import math

import pytest
import torch

from nerdf.train import compositing as comp


class TestFourierBasis:
    """The Fourier basis and series decoding: golden values, orthogonality, a plain sum."""

    def test_fourier_basis_golden_values(self):
        s = torch.tensor([0.0, 0.25, 0.5], dtype=torch.float64)
        b = comp.fourier_basis(s, 2)  # [cos 0, sin 2pi s, cos 2pi s, sin 4pi s]
        expected = torch.tensor([
            [1.0, 0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0, 0.0],
            [1.0, 0.0, -1.0, 0.0],
        ], dtype=torch.float64)
        assert torch.allclose(b, expected, atol=1e-12)

    def test_fourier_basis_orthogonality_closed_form_integral(self):
        """Integral over [0, 1] of B_i B_j is 1 for i = j = 0, 1/2 on the rest of the diagonal, else 0."""
        n = 20000
        s = (torch.arange(n, dtype=torch.float64) + 0.5) / n
        b = comp.fourier_basis(s, 12)
        gram = b.T @ b / n
        expected = torch.diag(torch.tensor([1.0] + [0.5] * 23, dtype=torch.float64))
        assert torch.allclose(gram, expected, atol=1e-6)

    def test_decode_series_matches_manual_sum(self):
        g = torch.Generator().manual_seed(0)
        coeffs = torch.randn(5, 4, 6, generator=g, dtype=torch.float64)
        s = comp.bin_centres(7, dtype=torch.float64)
        basis = comp.fourier_basis(s, 3)
        values = comp.decode_series(coeffs, basis)
        manual = torch.einsum("rck,sk->rcs", coeffs, basis)
        assert values.shape == (5, 4, 7) and torch.allclose(values, manual)
        per_ray = comp.decode_series(coeffs, basis.expand(5, -1, -1))
        assert torch.allclose(per_ray, manual)


class TestCompositingLimits:
    """Compositing limits: constant colour stays constant, a delta gives one-hot weights."""

    def test_constant_colour_stays_constant(self):
        sigma = torch.rand(10, 64) * 5
        rgb = torch.tensor([0.2, 0.5, 0.7]).expand(10, 64, 3)
        w = comp.compositing_weights(sigma, torch.full((10, 1), 1 / 64))
        t = torch.linspace(0, 1, 64).expand(10, -1)
        colour, _, opacity = comp.composite(w, rgb, t, torch.tensor([0.2, 0.5, 0.7]), t[:, -1:])
        assert torch.allclose(colour, rgb[:, 0], atol=1e-6)
        assert ((opacity >= 0) & (opacity <= 1 + 1e-6)).all()

    def test_delta_density_gives_one_hot_weights(self):
        sigma = torch.zeros(1, 64)
        sigma[0, 20] = 1e6
        w = comp.compositing_weights(sigma, torch.full((1, 1), 1 / 64))
        expected = torch.zeros(1, 64)
        expected[0, 20] = 1.0
        assert torch.allclose(w, expected, atol=1e-6)
        t = comp.bin_centres(64)[None]
        _, depth, _ = comp.composite(w, torch.zeros(1, 64, 3), t, torch.zeros(3), t[:, -1:])
        assert torch.allclose(depth, t[:, 20])


class TestWeightsStayFinite:
    """Weights stay finite and in range at extreme densities; opaque samples block."""

    @pytest.mark.parametrize("magnitude", [0.0, 1e-30, 1e-6, 1.0, 1e6, 1e30, float("inf")])
    def test_weights_finite_over_extreme_densities(self, magnitude):
        sigma = torch.full((3, 64), magnitude)
        w = comp.compositing_weights(sigma, torch.full((3, 1), 1 / 64))
        assert torch.isfinite(w).all()
        assert (w >= 0).all() and (w.sum(-1) <= 1 + 1e-5).all()

    def test_huge_density_blocks_what_lies_behind(self):
        """Exclusive cumsum by shifting: an opaque sample is never undone by cancellation."""
        sigma = torch.tensor([[1.0, 1e30, 1.0, 1.0]])
        w = comp.compositing_weights(sigma, torch.ones(1, 1))
        assert w[0, 2:].abs().max() == 0.0
        assert torch.allclose(w.sum(), torch.tensor(1.0))


class TestClosedFormIntegrals:
    """Quadrature and Monte Carlo opacities agree with closed-form integrals."""

    def test_quadrature_converges_to_closed_form_for_constant_density(self):
        """Constant sigma over [0, 1]: opacity = 1 - exp(-sigma) exactly, for any sample count."""
        for n in (8, 64, 512):
            w = comp.compositing_weights(torch.full((1, n), 3.0), torch.full((1, 1), 1 / n))
            assert torch.allclose(w.sum(), torch.tensor(1 - math.exp(-3.0)), atol=1e-6)

    def test_monte_carlo_agrees_with_closed_form_for_linear_density(self):
        """sigma(s) = a s: transmittance to s is exp(-a s^2 / 2); random jittered samples agree."""
        a, n = 4.0, 4096
        g = torch.Generator().manual_seed(0)
        s = torch.sort(torch.rand(1, n, generator=g, dtype=torch.float64), dim=-1).values
        edges = torch.cat([torch.zeros(1, 1, dtype=torch.float64), (s[:, 1:] + s[:, :-1]) / 2,
                           torch.ones(1, 1, dtype=torch.float64)], -1)
        w = comp.compositing_weights(a * s, edges[:, 1:] - edges[:, :-1])
        assert torch.allclose(w.sum(), torch.tensor(1 - math.exp(-a / 2), dtype=torch.float64),
                              atol=2e-3)


class TestGradient:
    """Compositing and Fourier decoding pass float64 gradcheck."""

    def test_compositing_gradients_float64(self):
        g = torch.Generator().manual_seed(3)
        sigma = (torch.rand(2, 6, generator=g, dtype=torch.float64) * 3).requires_grad_()
        rgb = torch.rand(2, 6, 3, generator=g, dtype=torch.float64).requires_grad_()
        t = comp.bin_centres(6, dtype=torch.float64).expand(2, -1)
        bg = torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64)

        def fn(sig, col):
            w = comp.compositing_weights(sig, torch.full((2, 1), 0.3, dtype=torch.float64))
            return comp.composite(w, col, t, bg, t[:, -1:])

        assert torch.autograd.gradcheck(fn, (sigma, rgb))

    def test_fourier_decode_gradients_float64(self):
        g = torch.Generator().manual_seed(4)
        coeffs = torch.randn(2, 4, 8, generator=g, dtype=torch.float64).requires_grad_()
        s = torch.rand(2, 5, generator=g, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda c: comp.decode_series(c, comp.fourier_basis(s, 4)),
                                        (coeffs,))
