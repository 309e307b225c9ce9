"""The NeRDF ray encoding (paper Sec. 3.3): origin PE + direction SH + PE of points along the ray.

With the defaults (10 frequencies, SH degrees 0..7, 16 points) a ray becomes
63 + 64 + 16 * 63 = 1135 numbers. This exact code runs in training and inside the exported graph.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from nerdf.runtime.cameras import MIN_DIRECTION

# Octaves evaluated with a real sin/cos; the ones between come from double-angle identities.
# Restarting every 5 octaves keeps the float32 error of the top octave near 1e-6 (a chain of 9
# doublings reaches 5e-5); tests/test_encoding.py measures it against float64.
RESTART_EVERY = 5


def positional_encoding(x: Tensor, n_freqs: int, dim: int = -1) -> Tensor:
    """NeRF positional encoding with the raw input included.

        gamma(x) = [x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x)]

    (frequencies 2^k without a factor pi, as NeRF's released code does.) Only every
    RESTART_EVERY-th octave calls sin/cos; the others use sin 2a = 2 sin a cos a and
    cos 2a = (cos a - sin a)(cos a + sin a): multiplies instead of transcendental calls, which is
    what makes the exported encoding cheap. Training uses this same function.

    Args:
        x: [..., C] (or channels along ``dim``)
        dim: the channel axis; encode_rays passes 0 (channel-major [C, R] tensors, see there).
    Returns:
        [..., C * (1 + 2 L)], ordered [x, sin_0, cos_0, sin_1, cos_1, ...] with each block [..., C].
    """
    parts = [x]
    sin = cos = x
    for k in range(n_freqs):
        if k % RESTART_EVERY == 0:
            scaled = x * float(2 ** k)  # exact in floating point: a power of two
            sin, cos = torch.sin(scaled), torch.cos(scaled)
        else:
            sin, cos = 2.0 * sin * cos, (cos - sin) * (cos + sin)
        parts += [sin, cos]
    return torch.cat(parts, dim=dim)


def pe_dim(channels: int, n_freqs: int) -> int:
    return channels * (1 + 2 * n_freqs)


def _sh_normalisation(l: int, m: int) -> float:
    """K_lm = sqrt((2l + 1) / (4 pi) * (l - m)! / (l + m)!), times sqrt(2) for m != 0 (real SH)."""
    k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))
    return k * (math.sqrt(2.0) if m != 0 else 1.0)


def spherical_harmonics(dirs: Tensor, n_degrees: int = 8, dim: int = -1) -> Tensor:
    """Real, orthonormal spherical harmonics of unit directions, degrees l = 0 .. n_degrees - 1.

    Built from polynomials only (no trig), so the same code exports to ONNX:
        Y_l^m  = K_lm * Q_l^|m|(z) * Re((x + i y)^m)   for m > 0
        Y_l^-m = K_lm * Q_l^|m|(z) * Im((x + i y)^m)
        Y_l^0  = K_l0 * Q_l^0(z)
    where P_l^m(z) = (1 - z^2)^(m/2) Q_l^m(z) is the associated Legendre function (no
    Condon-Shortley phase), computed by the standard three-term recurrence in l.

    Args:
        dirs: [..., 3] unit vectors (or the 3 components along ``dim``).
        dim: the component axis, also the axis the harmonics are stacked along.
    Returns:
        [..., n_degrees^2], ordered l = 0.., and within l by m = -l .. l.
    """
    x, y, z = dirs.unbind(dim)
    # Re/Im of (x + i y)^m for m = 0 .. L-1.
    cos_m, sin_m = [torch.ones_like(x)], [torch.zeros_like(x)]
    for _ in range(1, n_degrees):
        c, s = cos_m[-1], sin_m[-1]
        cos_m.append(x * c - y * s)
        sin_m.append(x * s + y * c)
    # Q[l][m] for 0 <= m <= l < L.
    q: dict[tuple[int, int], Tensor] = {}
    double_factorial = 1.0
    for m in range(n_degrees):
        if m > 0:
            double_factorial *= 2 * m - 1
        q[m, m] = torch.full_like(z, double_factorial)
        if m + 1 < n_degrees:
            q[m + 1, m] = (2 * m + 1) * z * q[m, m]
        for l in range(m + 2, n_degrees):
            q[l, m] = ((2 * l - 1) * z * q[l - 1, m] - (l + m - 1) * q[l - 2, m]) / (l - m)
    out = []
    for l in range(n_degrees):
        for m in range(-l, l + 1):
            a = abs(m)
            angular = cos_m[a] if m >= 0 else sin_m[a]
            out.append(_sh_normalisation(l, a) * q[l, a] * angular)
    return torch.stack(out, dim=dim)


def stratified_s(n_rays: int, n_points: int, jitter: bool, generator: torch.Generator | None = None,
                 device=None, dtype=torch.float32) -> Tensor:
    """Positions s in [0, 1] of the encoded path points: bin centres, or jittered within bins.

    Returns:
        [n_rays, n_points] if jitter, else [1, n_points] (broadcasts over rays).
    """
    edges = torch.arange(n_points, device=device, dtype=dtype) / n_points
    if not jitter:
        return (edges + 0.5 / n_points)[None]
    u = torch.rand(n_rays, n_points, generator=generator, device=device, dtype=dtype)
    return edges[None] + u / n_points


def unit_directions(d: Tensor, min_scale: float = MIN_DIRECTION) -> Tensor:
    """d / |d| for any finite d, [..., 3] -> [..., 3], without overflow or underflow.

        u = d / m, m = max(max_i |d_i|, min_scale);   d_unit = u / max(|u|, 1)

    Scaling by the largest component first puts |u| in [1, sqrt 3], so |u|^2 neither overflows
    (|d| > 1.8e19 in float32) nor underflows (|d| < 1e-19) as |d|^2 would; a zero-length d (max
    |d_i| < min_scale) maps continuously to ~0, whose spherical harmonics are finite.
    """
    u = d / torch.clamp(d.abs().amax(dim=-1, keepdim=True), min=min_scale)
    return u / torch.sqrt(torch.clamp((u * u).sum(-1, keepdim=True), min=1.0))


COMPONENTS = ("origin", "direction", "points")


def parse_components(text: str) -> tuple[str, ...]:
    """'origin,direction,points' (any non-empty subset, any order) -> the canonical-order tuple.
    The paper's Table 7 ablates exactly these three."""
    names = {v.strip() for v in text.split(",") if v.strip()}
    unknown = names - set(COMPONENTS)
    if unknown or not names:
        raise ValueError(f"encoding components must be a non-empty subset of "
                         f"{','.join(COMPONENTS)}, got {text!r}")
    return tuple(c for c in COMPONENTS if c in names)


def encode_rays(o_s: Tensor, d_s: Tensor, s_points: Tensor, n_freqs: int = 10,
                n_sh_degrees: int = 8, components: tuple[str, ...] = COMPONENTS) -> Tensor:
    """Encode model-space rays for the student MLP.

    The features are built channel-major, as [F, R] with every ray along the contiguous axis,
    and returned as its transposed view [R, F]. The values and their order are those of
    concatenating [R, .] blocks, but each concatenation then copies a few long rows instead of
    ~100 short pieces per ray: in the exported graph the [R, F]-wise concat of the 43 encoding
    blocks cost more than all sin/cos together (profiled: 1.5 s of a 40 s frame), while the
    transposed view folds into the first MLP layer's GEMM (transA) for free.

    Args:
        o_s, d_s: [R, 3] model-space ray (rayspace.RaySpace), point p(s) = o_s + s d_s.
        s_points: [R, N] or [1, N] positions of the path points.
        components: which of PE(origin), SH(direction), PE(points) to include (ablations).
    Returns:
        [R, pe_dim(3, L) * (1 + N) + n_sh_degrees^2]: [PE(o_s), SH(d_s/|d_s|), PE(p(s_1..N))],
        p(s_n) at columns 3n .. 3n+2 of the points block. A non-contiguous view.
        (d_s / |d_s| via unit_directions: safe for any finite d_s, zero included.)
    """
    n_points = s_points.shape[-1]
    o_t, d_t = o_s.t(), d_s.t()                                             # [3, R]
    blocks = []
    if "origin" in components:
        blocks.append(positional_encoding(o_t, n_freqs, dim=0))
    if "direction" in components:
        blocks.append(spherical_harmonics(unit_directions(d_s).t(), n_sh_degrees, dim=0))
    if "points" in components:
        # Row 3n + c of the points block is o_c + s_n d_c.
        s_t = s_points.t().repeat_interleave(3, dim=0)                      # [3N, R] or [3N, 1]
        points_t = o_t.repeat(n_points, 1) + s_t * d_t.repeat(n_points, 1)  # [3N, R]
        blocks.append(positional_encoding(points_t, n_freqs, dim=0))
    return torch.cat(blocks, dim=0).t()


def encoding_dim(n_freqs: int = 10, n_sh_degrees: int = 8, n_points: int = 16,
                 components: tuple[str, ...] = COMPONENTS) -> int:
    return (pe_dim(3, n_freqs) * (("origin" in components) + n_points * ("points" in components))
            + n_sh_degrees ** 2 * ("direction" in components))
