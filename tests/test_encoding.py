"""Ray encoding: positional encoding, spherical harmonics, path points (smoke, cardinality,
golden values, orthonormality, precision at the top octave, gradient checks)."""

import math

import pytest
import torch

from nerdf.train.encoding import (
    encode_rays,
    encoding_dim,
    positional_encoding,
    spherical_harmonics,
    stratified_s,
)


def fibonacci_sphere(n: int) -> torch.Tensor:
    """Nearly uniform points on the unit sphere (equal-area quadrature nodes)."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5 ** 0.5) * i
    r = torch.sqrt(1 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)


class TestCardinality:
    """The encoding has the paper's 1135 features, and each variant is a block of it."""

    def test_encoding_dim_is_1135_with_paper_defaults(self):
        assert encoding_dim(10, 8, 16) == 63 + 64 + 16 * 63 == 1135
        o = torch.zeros(5, 3)
        d = torch.tensor([[0.0, 0.0, 1.0]]).repeat(5, 1)
        assert encode_rays(o, d, stratified_s(5, 16, False)).shape == (5, 1135)

    @pytest.mark.parametrize("components", [("direction", "origin"), ("points",), ("direction", "points"),
                                            ("origin", "points")])
    def test_encoding_components_are_blocks_of_the_full_encoding(self, components):
        """Each Table-7 variant is the full encoding with the other blocks left out, in order."""
        from nerdf.train.encoding import COMPONENTS, parse_components

        g = torch.Generator().manual_seed(3)
        o, d = torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g)
        s = stratified_s(6, 4, False)
        full = encode_rays(o, d, s, 3, 4)
        blocks = dict(zip(COMPONENTS, torch.split(full, [21, 16, 4 * 21], dim=1)))
        names = parse_components(",".join(components))
        got = encode_rays(o, d, s, 3, 4, names)
        assert got.shape == (6, encoding_dim(3, 4, 4, names))
        assert torch.equal(got, torch.cat([blocks[n] for n in names], dim=1))


class TestPositionalEncoding:
    """Positional encoding matches sin/cos of 2^k x, to 1e-5 at the top octave."""

    def test_positional_encoding_matches_closed_form_in_float64(self):
        x = torch.linspace(-1.5, 1.5, 301, dtype=torch.float64)[:, None]
        pe = positional_encoding(x, 10)
        assert pe.shape == (301, 21)
        assert torch.equal(pe[:, 0:1], x)
        for k in range(10):
            assert torch.allclose(pe[:, 1 + 2 * k], torch.sin(x[:, 0] * 2 ** k), atol=1e-12)
            assert torch.allclose(pe[:, 2 + 2 * k], torch.cos(x[:, 0] * 2 ** k), atol=1e-12)

    def test_positional_encoding_float32_top_octave_within_1e5_of_direct_sin(self):
        """The double-angle shortcut is as good as calling sin(2^9 x) directly, within 1e-5."""
        g = torch.Generator().manual_seed(0)
        x = torch.rand(100000, 1, generator=g) * 2 - 1
        pe = positional_encoding(x, 10).double()
        exact = x.double() * 2 ** 9
        assert (pe[:, 19] - torch.sin(exact[:, 0])).abs().max() < 1e-5
        assert (pe[:, 20] - torch.cos(exact[:, 0])).abs().max() < 1e-5
        direct = torch.sin(x * 2 ** 9).double()[:, 0]
        assert (pe[:, 19] - direct).abs().max() < 1e-5


class TestSphericalHarmonics:
    """Spherical harmonics: orthonormal, golden low orders, no duplicated function."""

    def test_spherical_harmonics_are_orthonormal_over_the_sphere(self):
        dirs = fibonacci_sphere(200_000)
        y = spherical_harmonics(dirs, 8)
        assert y.shape == (200_000, 64)
        gram = (y.T @ y) * (4 * math.pi / dirs.shape[0])
        assert torch.allclose(gram, torch.eye(64, dtype=torch.float64), atol=1e-4)

    def test_spherical_harmonics_low_orders_golden_values(self):
        d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
        y = spherical_harmonics(d, 2)
        c0 = 0.5 / math.sqrt(math.pi)
        c1 = math.sqrt(3 / (4 * math.pi))
        assert torch.allclose(y[0], torch.tensor([c0, 0.0, c1, 0.0], dtype=torch.float64))
        # order within l=1 is m = -1 (y), 0 (z), +1 (x)
        assert torch.allclose(y[1], torch.tensor([c0, 0.0, 0.0, c1], dtype=torch.float64))

    def test_no_duplicated_basis_function(self):
        """The public release repeats one function at index 16; ours has 64 distinct ones."""
        y = spherical_harmonics(fibonacci_sphere(4096), 8)
        corr = torch.corrcoef(y[:, 1:].T)  # skip the constant l=0 term
        off = corr - torch.diag(torch.diag(corr))
        assert off.abs().max() < 0.2


class TestPathPoints:
    """Stratified path points stay in their bins; centres sit mid-bin."""

    def test_stratified_points_stay_in_their_bins(self):
        g = torch.Generator().manual_seed(1)
        s = stratified_s(1000, 16, True, g)
        bins = torch.floor(s * 16)
        assert torch.equal(bins, torch.arange(16.0).expand(1000, -1))
        centres = stratified_s(3, 16, False)
        assert centres.shape == (1, 16) and torch.allclose(centres[0, 0], torch.tensor(1 / 32))


class TestGradient:
    """The ray encoding passes float64 gradcheck."""

    def test_encoding_gradients_float64(self):
        g = torch.Generator().manual_seed(2)
        o = torch.randn(3, 3, dtype=torch.float64, generator=g).requires_grad_()
        d = torch.randn(3, 3, dtype=torch.float64, generator=g).requires_grad_()
        s = stratified_s(3, 4, False, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda a, b: encode_rays(a, b, s, n_freqs=3, n_sh_degrees=4),
                                        (o, d))


class TestEncodingStaysFinite:
    """The encoding stays finite from tiny to huge ray magnitudes."""

    @pytest.mark.parametrize("scale", [1e-8, 1.0, 1e4])
    def test_encoding_finite_for_extreme_magnitudes(self, scale):
        o = torch.full((4, 3), scale)
        d = torch.full((4, 3), scale)
        assert torch.isfinite(encode_rays(o, d, stratified_s(4, 16, False))).all()


class TestExceptions:
    """Bad encoding component lists are refused with a ValueError."""

    @pytest.mark.parametrize("text", ["", "origin,colour", ","])
    def test_bad_encoding_components(self, text):
        from nerdf.train.encoding import parse_components

        with pytest.raises(ValueError, match="encoding components"):
            parse_components(text)
