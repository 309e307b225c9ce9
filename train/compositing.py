"""Fourier radiance distributions and volume compositing as small pure functions (torch).

Shapes: R rays, S samples along each ray, K Fourier frequencies (2K basis functions).
The same functions run in training, evaluation and inside the exported ONNX graph, so they avoid
ops that do not export (torch.cumprod, torch.searchsorted) and never use a 1e10 last interval.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.nn import functional as F

# Optical depth of one sample is capped: beyond it the sample is opaque to float precision
# anyway (exp(-1e4) == 0 in float32 and float16), and the cap keeps later sums finite in fp16.
MAX_OPTICAL_DEPTH = 1e4


def fourier_basis(s: Tensor, n_freqs: int) -> Tensor:
    """Fourier basis of the radiance distribution (paper Eq. 6-8, period T = 1 on s).

        B_i(s) = cos(i pi s)        for even i
        B_i(s) = sin((i + 1) pi s)  for odd i,     i = 0 .. 2K - 1,
    i.e. cos(2 pi k s) for k = 0 .. K-1 interleaved with sin(2 pi k s) for k = 1 .. K.

    Args:
        s: [...] positions in [0, 1].
    Returns:
        [..., 2K]
    """
    if (s.dim() >= 2 and s.dtype in (torch.float32, torch.float64) and not s.requires_grad
            and not _tracing()):
        # The same numbers, 3-4x faster on a [2048, 64] batch (the VDC's teacher positions): one
        # cos and one sin per basis function, each over a contiguous [..., K] phase (a strided
        # slice falls off torch's vectorised path, ~15x slower), interleaved by the complex
        # pair (cos, sin) -> [..., K, 2] (a stack along the last axis copies ~6x slower), in
        # place of cos and sin of all 2K phases and a broadcast where. Per-ray positions only:
        # the result views a complex tensor's storage, which a saved or exported buffer (the
        # student's 1-D render_basis) should not.
        two_k = torch.arange(0, 2 * n_freqs, 2, device=s.device, dtype=s.dtype)
        cos = torch.cos(s[..., None] * (two_k * math.pi))           # cos(2 pi k s), k = 0..K-1
        sin = torch.sin(s[..., None] * ((two_k + 2) * math.pi))     # sin(2 pi k s), k = 1..K
        return torch.view_as_real(torch.complex(cos, sin)).flatten(-2)
    i = torch.arange(2 * n_freqs, device=s.device, dtype=s.dtype)
    freq = torch.where(i % 2 == 0, i, i + 1) * math.pi
    phase = s[..., None] * freq
    return torch.where(i % 2 == 0, torch.cos(phase), torch.sin(phase))


def _tracing() -> bool:
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


def decode_at(coeffs: Tensor, s: Tensor, n_freqs: int) -> Tensor:
    """One Fourier series per ray evaluated at that ray's own positions, in float32 whatever the
    autocast (the VDC's student density at the teacher's samples).

        out[r, m] = sum_i coeffs[r, i] B_i(s[r, m])

    When every ray has the same positions (a teacher's bin centres: the grid and analytic
    teachers render at bin centres) they share one [M, 2K] basis and the sum is one matrix
    product; otherwise a per-ray [R, M, 2K] basis and a batched matrix-vector product. Equal to
    ``(fourier_basis(s, K) * coeffs[:, None]).sum(-1)`` to float rounding (the summation order).

    Args:
        coeffs: [R, 2K]; s: [R, M] or [1, M] positions in [0, 1].
    Returns:
        [R, M]
    """
    with torch.autocast(coeffs.device.type, enabled=False):
        coeffs = coeffs.float() if coeffs.dtype in (torch.float16, torch.bfloat16) else coeffs
        s = s.to(coeffs.dtype)
        if s.shape[0] == 1 or bool((s == s[:1]).all()):
            return coeffs @ fourier_basis(s[0], n_freqs).t()
        return torch.bmm(fourier_basis(s, n_freqs), coeffs[..., None])[..., 0]


def bin_centres(n_samples: int, device=None, dtype=torch.float32) -> Tensor:
    """The S uniform rendering positions (j + 0.5) / S, j = 0 .. S-1. Returns [S]."""
    return (torch.arange(n_samples, device=device, dtype=dtype) + 0.5) / n_samples


def decode_series(coeffs: Tensor, basis: Tensor) -> Tensor:
    """Evaluate Fourier series.

    Args:
        coeffs: [R, C, 2K] coefficients of C series per ray (density and 3 colours: C = 4).
        basis:  [S, 2K] shared sample positions, or [R, S, 2K] per-ray positions.
    Returns:
        [R, C, S] series values.
    """
    if basis.dim() == 2:
        return coeffs @ basis.transpose(0, 1)
    return coeffs @ basis.transpose(1, 2)


def density_activation(raw: Tensor, kind: str) -> Tensor:
    """Non-negative density from a raw series value: relu or softplus."""
    if kind == "relu":
        return F.relu(raw)
    if kind == "softplus":
        return F.softplus(raw)
    raise ValueError(f"unknown density activation {kind!r}")


def exclusive_cumsum(x: Tensor) -> Tensor:
    """[R, S] -> [R, S] with out[:, j] = sum_{i<j} x[:, i].

    Shifted inclusive cumsum, not cumsum(x) - x: the subtraction cancels catastrophically after a
    huge sample and would let light through an opaque one.
    """
    inclusive = torch.cumsum(x, dim=-1)
    return torch.cat([torch.zeros_like(x[:, :1]), inclusive[:, :-1]], dim=-1)


def compositing_weights(sigma: Tensor, delta: Tensor) -> Tensor:
    """Volume rendering weights w_j = T_j (1 - exp(-sigma_j delta_j)), T_j = exp(-sum_{i<j} sigma_i delta_i).

    Args:
        sigma: [R, S] non-negative densities.
        delta: [R, 1] or [R, S] interval lengths.
    Returns:
        [R, S] weights in [0, 1], summing to at most 1 along the ray.
    """
    tau = torch.clamp(sigma * delta, min=0.0, max=MAX_OPTICAL_DEPTH)
    transmittance = torch.exp(-exclusive_cumsum(tau))
    return transmittance * (1.0 - torch.exp(-tau))


def composite(weights: Tensor, rgb: Tensor, t: Tensor, background: Tensor, t_background: Tensor
              ) -> tuple[Tensor, Tensor, Tensor]:
    """Composite per-sample colour and depth.

        rgb   = sum_j w_j c_j + (1 - opacity) * background
        depth = sum_j w_j t_j + (1 - opacity) * t_background
        opacity = sum_j w_j

    Args:
        weights: [R, S]; rgb: [R, S, 3]; t: [R, S] world ray parameter of each sample;
        background: [3]; t_background: [R, 1] depth assigned to what lies behind the volume.
    Returns:
        rgb [R, 3], depth [R], opacity [R]
    """
    depth, opacity = composite_depth(weights, t, t_background)
    rest = (1.0 - opacity).clamp(min=0.0)  # never negative, as in composite_channels
    colour = (weights[..., None] * rgb).sum(dim=1) + rest[:, None] * background
    return colour, depth, opacity


def composite_depth(weights: Tensor, t: Tensor, t_background: Tensor) -> tuple[Tensor, Tensor]:
    """Expected depth and opacity: depth = sum_j w_j t_j + (1 - opacity) t_background.

    Args:
        weights, t: [R, S]; t_background: [R, 1].
    Returns:
        depth [R], opacity [R]
    """
    opacity = weights.sum(dim=-1)
    depth = (weights * t).sum(dim=-1) + (1.0 - opacity).clamp(min=0.0) * t_background[:, 0]
    return depth, opacity


def composite_channels(weights: Tensor, values: Tensor, background: Tensor) -> Tensor:
    """Composite C per-sample channels stored channel-major, over a background.

        out_c = sum_j w_j v_cj + (1 - sum_j w_j) * background_c

    The same sum as ``composite``'s colour, for values laid out [R, C, S] as the Fourier decode
    produces them: the samples stay the contiguous axis, which in the exported graph avoids an
    [R, S, C] transpose and a broadcast multiply whose inner axis is only C = 3 wide (onnxruntime
    profiled that one Mul at 1.5 s of a 40 s frame).

    Args:
        weights: [R, S]; values: [R, C, S]; background: [C].
    Returns:
        [R, C]
    """
    # The weights' sum may round a few ulps past 1; the light left for the background is never
    # negative (else a background channel of 1 over a black sample gives rgb = -3e-8).
    rest = (1.0 - weights.sum(dim=-1, keepdim=True)).clamp(min=0.0)
    return (values * weights[:, None, :]).sum(dim=-1) + rest * background


def normalise_along_ray(sigma: Tensor, eps: float = 1e-8) -> Tensor:
    """sigma / sum(sigma) along the last axis (used by the volume density constraint)."""
    return sigma / (sigma.sum(dim=-1, keepdim=True) + eps)
