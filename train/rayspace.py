"""The ray parameterisation shared by teacher, student and the exported graph (torch).

Every world ray (o, d) of a scene maps to a *model-space* ray p(s) = o_s + s * d_s with s in [0, 1]:

- ``ndc`` scenes (forward-facing): (o_s, d_s) are NeRF's NDC ray; s = 0 is the near plane z = -near
  and s -> 1 is infinity.
- ``bounded`` scenes: o_s = (o + near d) / pos_scale and d_s = (far - near) d / pos_scale, so that
  s = (t - near) / (far - near) and model-space points lie roughly in [-1, 1].

Densities learned in model space integrate with delta = |d_s| * ds (DESIGN section 2). ``t_of_s``
gives the world ray parameter t (point = o + t d, d unnormalised) of a model-space s, for depth.

This module is the torch twin of ``nerdf.runtime.cameras.ndc_rays``; tests check they agree.

Numerical safety (what the exported graph relies on; tests/test_numerics.py): for every finite
float32 ray the outputs are finite. NDC directions are scaled to max |d_i| = 1 first (NDC depends on
the direction only, so the grazing clamp d_z <= -NDC_EPS is an angle, not a length); the origin's
NDC z is the constant -1 it is on the near plane (computing it cancels catastrophically for far
origins); the near-plane shift and world depths are clamped to +-DEPTH_LIMIT and model-space
coordinates to +-MODEL_LIMIT, which keeps |d_s|^2 (the interval length) finite. Zero-length
directions (max |d_i| < MIN_DIRECTION) are handled, not rejected, because the graph can be run
without our runtime: in bounded scenes they have zero extent (nothing is hit: background, opacity
0); in NDC they become the ray along -z, with depth clamped. None of these clamps acts on a ray that
sees the scene.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nerdf.runtime.cameras import DEPTH_LIMIT, MIN_DIRECTION, MODEL_LIMIT, NDC_EPS
from nerdf.runtime.contract import SceneInfo


class RaySpace(nn.Module):
    """Maps world rays to model-space rays and model-space s back to world t.

    Scene constants are plain Python floats so they fold into an exported graph as constants.
    """

    def __init__(self, scene: SceneInfo) -> None:
        super().__init__()
        self.kind = scene.kind
        self.near = float(scene.near)
        self.far = float(scene.far)
        self.pos_scale = float(scene.pos_scale)
        if self.kind == "ndc":
            self.ndc_near = float(scene.ndc["near"])
            self.ax = -2.0 * float(scene.ndc["focal"]) / float(scene.ndc["width"])
            self.ay = -2.0 * float(scene.ndc["focal"]) / float(scene.ndc["height"])

    def forward(self, rays_o: Tensor, rays_d: Tensor) -> tuple[Tensor, Tensor]:
        """World rays [R, 3] -> model-space (o_s [R, 3], d_s [R, 3]), each within +-MODEL_LIMIT."""
        if self.kind == "bounded":
            o_s = (rays_o + self.near * rays_d) / self.pos_scale
            d_s = rays_d * ((self.far - self.near) / self.pos_scale)
        else:
            # NDC, as runtime.cameras.ndc_rays; on the near plane o_z = -near, so
            # o' = (-a_x o_x / near, -a_y o_y / near, -1), d' = (a_x (d_x/d_z + o_x/near), ..., 2).
            d, dz, t = self._near_plane(rays_o, rays_d)
            o_xy = rays_o[:, :2] + t * d[:, :2]
            a_xy = rays_o.new_tensor([self.ax, self.ay])
            ones = torch.ones_like(dz)
            o_s = torch.cat([(-a_xy / self.ndc_near) * o_xy, -ones], dim=1)
            d_s = torch.cat([a_xy * (d[:, :2] / dz + o_xy / self.ndc_near), 2.0 * ones], dim=1)
        return (torch.clamp(o_s, -MODEL_LIMIT, MODEL_LIMIT),
                torch.clamp(d_s, -MODEL_LIMIT, MODEL_LIMIT))

    def _near_plane(self, rays_o: Tensor, rays_d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """NDC only: the scaled direction d = rays_d / m, m = max(max_i |rays_d_i|, MIN_DIRECTION)
        [R, 3], its clamped z [R, 1] (<= -NDC_EPS) and the shift t [R, 1] (within +-DEPTH_LIMIT)
        that takes the origin onto the near plane: (rays_o + t d)_z = -near."""
        d = rays_d / direction_scale(rays_d)
        dz = torch.clamp(d[:, 2:3], max=-NDC_EPS)
        t = torch.clamp(-(self.ndc_near + rays_o[:, 2:3]) / dz, -DEPTH_LIMIT, DEPTH_LIMIT)
        return d, dz, t

    def t_background(self, rays_o: Tensor) -> Tensor:
        """[R, 1] depth given to light from behind the volume: the scene's far bound.

        (Not t at s -> 1: in NDC that is ~128 x the near plane, and a few percent of residual
        transparency would then swamp the expected depth.)
        """
        return torch.full_like(rays_o[:, :1], self.far)

    def model_point(self, points: Tensor) -> Tensor:
        """World points [R, 3] -> the model-space points [R, 3] the rays through them reach.

            bounded: p_s = p / pos_scale;
            ndc:     p_s = (a_x x / z, a_y y / z, 1 + 2 near / z), z clamped to <= -NDC_EPS near
                     (in front of the camera; a point behind it takes the nearest valid z),
        so that model_point(o + t_of_s(o, d, s) d) = o_s + s d_s. Within +-MODEL_LIMIT.
        """
        if self.kind == "bounded":
            p = points / self.pos_scale
        else:
            z = torch.clamp(points[:, 2:3], max=-NDC_EPS * self.ndc_near)
            a_xy = points.new_tensor([self.ax, self.ay])
            p = torch.cat([a_xy * points[:, :2] / z, 1.0 + 2.0 * self.ndc_near / z], dim=1)
        return torch.clamp(p, -MODEL_LIMIT, MODEL_LIMIT)

    def t_of_s(self, rays_o: Tensor, rays_d: Tensor, s: Tensor) -> Tensor:
        """World ray parameter t for model-space s.

        Args:
            rays_o, rays_d: [R, 3] world rays.
            s: [R, M] or [M] values in [0, 1]; for NDC they are clamped below 1 (t -> inf at 1).
        Returns:
            t [R, M] with point = rays_o + t * rays_d.
        """
        if self.kind == "bounded":
            return (self.near + s * (self.far - self.near)).expand(rays_o.shape[0], -1)
        # Origin moved to the near plane at t_near; then NDC z of s is -1 + 2 s, i.e. world
        # z = -near / (1 - s), reached after a further -near * s / ((1 - s) d_z). Both are in units
        # of the scaled direction d = rays_d / m; t of rays_d is that divided by m.
        _, dz, t_near = self._near_plane(rays_o, rays_d)
        s = torch.clamp(s, max=1.0 - 1e-4)
        t = (t_near - self.ndc_near * s / ((1.0 - s) * dz)) / direction_scale(rays_d)
        return torch.clamp(t, -DEPTH_LIMIT, DEPTH_LIMIT)


def direction_scale(d: Tensor) -> Tensor:
    """[R, 3] -> [R, 1]: m = max(max_i |d_i|, MIN_DIRECTION), so that d / m has max |.| = 1 (or
    is ~0 for a zero-length d) and nothing is ever divided by zero."""
    return torch.clamp(d.abs().amax(dim=-1, keepdim=True), min=MIN_DIRECTION)
