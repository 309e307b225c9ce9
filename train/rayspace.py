"""The ray parameterisation shared by teacher, student and the exported graph (torch).

Every world ray (o, d) of a scene maps to a *model-space* ray p(s) = o_s + s * d_s with s in [0, 1]:

- ``ndc`` scenes (forward-facing): (o_s, d_s) are NeRF's NDC ray; s = 0 is the near plane z = -near
  and s -> 1 is infinity.
- ``bounded`` scenes: o_s = (o + near d) / pos_scale and d_s = (far - near) d / pos_scale, so that
  s = (t - near) / (far - near) and model-space points lie roughly in [-1, 1].

Densities learned in model space integrate with delta = |d_s| * ds (DESIGN section 2). ``t_of_s``
gives the world ray parameter t (point = o + t d, d unnormalised) of a model-space s, for depth.

This module is the torch twin of ``nerdf.runtime.cameras.ndc_rays``; tests check they agree.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nerdf.runtime.cameras import NDC_EPS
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
        """World rays [R, 3] -> model-space (o_s [R, 3], d_s [R, 3])."""
        if self.kind == "bounded":
            o_s = (rays_o + self.near * rays_d) / self.pos_scale
            d_s = rays_d * ((self.far - self.near) / self.pos_scale)
            return o_s, d_s
        # NDC, as runtime.cameras.ndc_rays: clamp so grazing/backward rays stay finite.
        dz = torch.clamp(rays_d[:, 2:3], max=-NDC_EPS)
        t = -(self.ndc_near + rays_o[:, 2:3]) / dz
        o = rays_o + t * torch.cat([rays_d[:, :2], dz], dim=1)
        oz = torch.clamp(o[:, 2:3], max=-NDC_EPS)
        o_s = torch.cat([self.ax * o[:, 0:1] / oz, self.ay * o[:, 1:2] / oz,
                         1.0 + 2.0 * self.ndc_near / oz], dim=1)
        d_s = torch.cat([self.ax * (rays_d[:, 0:1] / dz - o[:, 0:1] / oz),
                         self.ay * (rays_d[:, 1:2] / dz - o[:, 1:2] / oz),
                         -2.0 * self.ndc_near / oz], dim=1)
        return o_s, d_s

    def t_background(self, rays_o: Tensor) -> Tensor:
        """[R, 1] depth given to light from behind the volume: the scene's far bound.

        (Not t at s -> 1: in NDC that is ~128 x the near plane, and a few percent of residual
        transparency would then swamp the expected depth.)
        """
        return torch.full_like(rays_o[:, :1], self.far)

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
        # z = -near / (1 - s), reached after a further -near * s / ((1 - s) d_z).
        dz = torch.clamp(rays_d[:, 2:3], max=-NDC_EPS)
        t_near = -(self.ndc_near + rays_o[:, 2:3]) / dz
        s = torch.clamp(s, max=1.0 - 1e-4)
        return t_near - self.ndc_near * s / ((1.0 - s) * dz)
