"""The vanilla NeRF teacher: 8x256 MLP with a skip at layer 4, PE 10 (points) / 4 (directions),
coarse 64 + fine 128 hierarchical samples, all in model space (``rayspace.RaySpace``).

``forward(rays_o, rays_d) -> (rgb, depth, opacity)`` is what an ONNX export traces: world rays in,
no data-dependent Python control flow, no torch.searchsorted / torch.cumprod, no 1e10 interval.
The inverse-CDF sampler (``sample_pdf``) finds each draw's bin by counting how many CDF values it
is not below (a comparison and a sum) instead of a search, then gathers the bin's ends.

The coarse-only flag (config ``coarse_only``) renders with the 64 coarse samples alone (no fine
network, no resampling), the cheap variant issue D measures.

The view direction fed to the colour branch is the unit ray direction in the loaded world frame
(as NeRF does for LLFF, where points are NDC but directions are world directions).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor, nn

from nerdf.runtime.contract import SceneInfo
from nerdf.train import compositing as comp
from nerdf.train.encoding import positional_encoding
from nerdf.train.rayspace import RaySpace
from nerdf.train.teachers import (
    TeacherError,
    TeacherRender,
    interval_edges,
    render_in_chunks,
    sample_s,
)

DEFAULTS: dict[str, Any] = {
    "type": "nerf",
    "depth": 8,
    "width": 256,
    "skip": 4,            # the input is concatenated again after this many layers
    "pe_xyz": 10,
    "pe_dir": 4,
    "n_coarse": 64,
    "n_fine": 128,
    "coarse_only": False,
}


def nerf_config(**overrides) -> dict[str, Any]:
    """Full plain-dict NeRF config: DEFAULTS updated with overrides (unknown keys are errors)."""
    cfg = copy.deepcopy(DEFAULTS)
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise TeacherError(f"nerf teacher config: unknown keys {sorted(unknown)}")
    cfg.update(overrides)
    for key in ("depth", "width", "n_coarse"):
        if int(cfg[key]) < 1:
            raise TeacherError(f"nerf teacher config: {key} must be >= 1, got {cfg[key]}")
    if int(cfg["n_fine"]) < 0 or int(cfg["pe_xyz"]) < 0 or int(cfg["pe_dir"]) < 0:
        raise TeacherError("nerf teacher config: n_fine, pe_xyz and pe_dir must be >= 0")
    return cfg


class NerfMLP(nn.Module):
    """(PE(x), PE(d)) -> (sigma_raw [N], rgb [N, 3]) with NeRF's layout."""

    def __init__(self, depth: int, width: int, skip: int, pe_xyz: int, pe_dir: int) -> None:
        super().__init__()
        self.pe_xyz, self.pe_dir, self.skip = pe_xyz, pe_dir, skip
        in_x, in_d = 3 * (1 + 2 * pe_xyz), 3 * (1 + 2 * pe_dir)
        layers = []
        for i in range(depth):
            fan_in = in_x if i == 0 else width + (in_x if i == skip else 0)
            layers.append(nn.Linear(fan_in, width))
        self.layers = nn.ModuleList(layers)
        self.sigma = nn.Linear(width, 1)
        self.feature = nn.Linear(width, width)
        self.view = nn.Linear(width + in_d, width // 2)
        self.rgb = nn.Linear(width // 2, 3)

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        ex = positional_encoding(x, self.pe_xyz)
        h = ex
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                h = torch.cat([h, ex], dim=-1)
            h = torch.relu(layer(h))
        sigma_raw = self.sigma(h)[..., 0]
        view_in = torch.cat([self.feature(h), positional_encoding(d, self.pe_dir)], -1)
        v = torch.relu(self.view(view_in))
        # float32 out even under bf16 autocast: compositing (cumsum, exp) must not run in bf16.
        return sigma_raw.float(), torch.sigmoid(self.rgb(v)).float()


def sample_pdf(edges: Tensor, weights: Tensor, u: Tensor) -> Tensor:
    """Inverse-CDF sampling of a piecewise-constant density, without searchsorted.

    Args:
        edges: [R, B + 1] increasing bin edges; weights: [R, B] non-negative bin masses;
        u: [R, N] or [1, N] uniform numbers in [0, 1).
    Returns:
        [R, N] samples: u mapped through the inverse of the piecewise-linear CDF.
    """
    w = weights + 1e-5                                  # keeps empty rays sampling uniformly
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)   # [R, B + 1]
    u = u.expand(cdf.shape[0], -1).contiguous()
    n_bins = weights.shape[-1]
    # Bin of each draw: how many of the cdf values cdf[1..B] it is not below, i.e. the index
    # torch.searchsorted(cdf, u, right=True) - 1, clamped to a valid bin.
    below = (u[:, :, None] >= cdf[:, None, 1:]).to(torch.int64).sum(-1)
    below = torch.clamp(below, max=n_bins - 1)
    above = below + 1
    cdf_lo, cdf_hi = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    e_lo, e_hi = torch.gather(edges, 1, below), torch.gather(edges, 1, above)
    denom = cdf_hi - cdf_lo
    denom = torch.where(denom < 1e-5, torch.ones_like(denom), denom)
    return e_lo + (u - cdf_lo) / denom * (e_hi - e_lo)


class NerfTeacher(nn.Module):
    """Vanilla NeRF in model space.

    Args:
        config: plain dict (see DEFAULTS); scene: SceneInfo of the loaded frame; seed: init seed.
    """

    def __init__(self, config: dict[str, Any] | None, scene: SceneInfo, seed: int = 0) -> None:
        super().__init__()
        cfg = nerf_config(**{k: v for k, v in (config or {}).items() if k in DEFAULTS})
        self.config = cfg
        self.scene = scene
        self.rayspace = RaySpace(scene)
        with torch.random.fork_rng():
            torch.manual_seed(int(seed))
            args = (cfg["depth"], cfg["width"], cfg["skip"], cfg["pe_xyz"], cfg["pe_dir"])
            self.coarse = NerfMLP(*args)
            self.fine = NerfMLP(*args) if cfg["n_fine"] > 0 else None
        self.register_buffer("background", torch.tensor(scene.background, dtype=torch.float32),
                             persistent=False)

    @property
    def coarse_only(self) -> bool:
        return bool(self.config["coarse_only"]) or self.fine is None

    def set_render_samples(self, n_samples: int) -> None:
        """Not meaningful for NeRF's fixed hierarchical schedule; kept for the loader's API."""
        raise TeacherError("nerf teacher: the number of samples is fixed by n_coarse / n_fine")

    def query(self, x_model: Tensor, d: Tensor, fine: bool = True) -> tuple[Tensor, Tensor]:
        """Density (per model-space unit length) and colour at model-space points x [N, 3],
        d [N, 3] world ray directions (normalised here)."""
        net = self.fine if (fine and self.fine is not None) else self.coarse
        dirs = d / torch.sqrt(torch.clamp((d * d).sum(-1, keepdim=True), min=1e-24))
        sigma_raw, rgb = net(x_model, dirs)
        return torch.relu(sigma_raw), rgb

    def _shade(self, net: NerfMLP, o_s: Tensor, d_s: Tensor, dirs: Tensor, s: Tensor,
               d_norm: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Evaluate a network at samples s [R, M] -> (sigma_s [R, M], rgb [R, M, 3], weights)."""
        r, m = s.shape
        pts = o_s[:, None, :] + s[..., None] * d_s[:, None, :]
        sigma_raw, rgb = net(pts.reshape(-1, 3), dirs[:, None, :].expand(r, m, 3).reshape(-1, 3))
        sigma_s = torch.relu(sigma_raw).reshape(r, m) * d_norm
        edges = interval_edges(s)
        weights = comp.compositing_weights(sigma_s, edges[:, 1:] - edges[:, :-1])
        return sigma_s, rgb.reshape(r, m, 3), weights

    def render_rays(self, rays_o: Tensor, rays_d: Tensor, stratified: bool = False,
                    generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Full render, with coarse outputs for training.

        Returns dict: rgb, depth, opacity (final pass), s [R, M], sigma_s [R, M], and when the fine
        pass runs also rgb_coarse.
        """
        cfg = self.config
        r = rays_o.shape[0]
        o_s, d_s = self.rayspace(rays_o, rays_d)
        d_norm = torch.sqrt((d_s * d_s).sum(-1, keepdim=True))
        dirs = rays_d / torch.sqrt(torch.clamp((rays_d * rays_d).sum(-1, keepdim=True), min=1e-24))
        s_c = sample_s(r, cfg["n_coarse"], stratified, generator, device=rays_o.device,
                       dtype=rays_o.dtype)
        sigma_c, rgb_c, w_c = self._shade(self.coarse, o_s, d_s, dirs, s_c, d_norm)
        out: dict[str, Tensor] = {}
        if self.coarse_only:
            s, sigma_s, rgb, weights = s_c, sigma_c, rgb_c, w_c
        else:
            n_f = cfg["n_fine"]
            if stratified:
                u = torch.rand(r, n_f, generator=generator, device=rays_o.device, dtype=rays_o.dtype)
            else:
                u = comp.bin_centres(n_f, device=rays_o.device, dtype=rays_o.dtype)[None]
            s_f = sample_pdf(interval_edges(s_c), w_c.detach(), u).detach()
            s, _ = torch.sort(torch.cat([s_c, s_f], dim=-1), dim=-1)
            sigma_s, rgb, weights = self._shade(self.fine, o_s, d_s, dirs, s, d_norm)
            c_rgb, _, _ = comp.composite(w_c, rgb_c, s_c, self.background, s_c[:, -1:])
            out["rgb_coarse"] = c_rgb
        t = self.rayspace.t_of_s(rays_o, rays_d, s)
        colour, depth, opacity = comp.composite(weights, rgb, t, self.background,
                                                 self.rayspace.t_background(rays_o))
        out.update({"rgb": colour, "depth": depth, "opacity": opacity, "s": s, "sigma_s": sigma_s})
        return out

    def forward(self, rays_o: Tensor, rays_d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Export path: world rays [R, 3] -> (rgb [R, 3], depth [R], opacity [R]), deterministic."""
        out = self.render_rays(rays_o, rays_d)
        return out["rgb"], out["depth"], out["opacity"]

    def training_forward(self, rays_o: Tensor, rays_d: Tensor,
                         generator: torch.Generator | None = None) -> dict[str, Tensor]:
        return self.render_rays(rays_o, rays_d, stratified=True, generator=generator)

    @torch.no_grad()
    def render(self, rays_o: Tensor, rays_d: Tensor, chunk: int = 1024) -> TeacherRender:
        """Teacher protocol (deterministic samples, no gradients, chunked)."""
        return render_in_chunks(self.render_rays, rays_o, rays_d, chunk)

    def flops_per_ray(self) -> int:
        """2 x multiply-adds of the MLP evaluations per ray (coarse, plus fine when used)."""
        c = self.config
        in_x, in_d, w = 3 * (1 + 2 * c["pe_xyz"]), 3 * (1 + 2 * c["pe_dir"]), c["width"]
        macs = in_x * w + (c["depth"] - 1) * w * w + (in_x * w if 0 < c["skip"] < c["depth"] else 0)
        macs += w + w * w + (w + in_d) * (w // 2) + (w // 2) * 3
        n = c["n_coarse"] + (0 if self.coarse_only else c["n_coarse"] + c["n_fine"])
        return 2 * macs * n

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
