"""Texture at every pixel of an upsampled frame: one bilinear read a pixel of a learned texture.

A frame model (train/upsampler.py) evaluates the student once per f x f block; what the blocks
never sampled, texture finer than a block, is lost to any upsampler that sees only the blocks'
colours (on horns x4 loses 3.6 dB). But a forward-facing scene's texture is static and nearly
two-dimensional in NDC: an NDC ray's x, y change only with the small parallax term d_xy * s
along it, so the model-space (x, y) of the surface a pixel sees hardly depends on how well its
depth is known. So the frame keeps a learned texture in model space and reads it at each pixel's
surface point, bilinearly interpolated from the blocks' surface points:

    u_pixel = bilinear_f(u_block)                  u_block = box-normalised model-space surface
    t       = sum_p T_p(u_pixel[a_p], u_pixel[b_p])  (planes p over axes (a_p, b_p): xy for NDC
                                                     scenes; xy, xz and yz for bounded ones)
    rgb'    = rgb + W t                              per pixel, W [3, C]

T is [P, C, h, w], about one texel per frame pixel over the box (``texture_resolution``), and
starts at zero: a texel no training crop reached adds nothing (random starting texels behind a
learned head added noise there: on horns x4 they lost 0.3 dB against no texture). A read is four
taps of C channels a pixel (Gathers in the exported graph, train/feature_grid) and 3 C
multiply-adds: a small cost beside the student's evaluation of a block.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from nerdf.train.feature_grid import BOX, PLANE_AXES, sample_planes


def texture_planes(scene_kind: str) -> int:
    """Planes of a scene kind's texture: xy for NDC (forward-facing), all three when bounded."""
    return 1 if scene_kind == "ndc" else 3


def texture_resolution(scene_kind: str, width: int, height: int) -> list[int]:
    """[w, h] texels of each plane: one texel per frame pixel of a width x height camera. In NDC
    the reference image spans [-1, 1] of the box's +-1.6 in x and y; a bounded scene's planes
    get the frame's larger side both ways."""
    if scene_kind == "ndc":
        return [math.ceil(BOX["ndc"][0] * width), math.ceil(BOX["ndc"][1] * height)]
    side = max(width, height)
    return [side, side]


def surface_coords(student: nn.Module, rays_o: Tensor, rays_d: Tensor, depth: Tensor) -> Tensor:
    """Box-normalised model-space points u [R, 3] in [-1, 1] of the surfaces the rays [R, 3]
    see at world depth [R] (point = o + depth * d, the student's depth convention)."""
    points = rays_o + depth[:, None] * rays_d
    box = rays_o.new_tensor(BOX[student.scene.kind])
    return torch.clamp(student.rayspace.model_point(points) / box, -1.0, 1.0)


class FrameTexture(nn.Module):
    """forward(rgb [B, 3, H, W], u [B, 3, H, W]) -> rgb corrected by the texture at u."""

    def __init__(self, channels: int, resolution: list[int], planes: int) -> None:
        super().__init__()
        if channels < 1:
            raise ValueError(f"texture channels must be >= 1, got {channels}")
        if len(resolution) != 2 or min(int(r) for r in resolution) < 2:
            raise ValueError(f"texture resolution must be [w, h] >= 2, got {resolution}")
        if planes not in (1, 3):
            raise ValueError(f"a texture has 1 or 3 planes, got {planes}")
        w, h = int(resolution[0]), int(resolution[1])
        # Zero texels and a random decoding: the frame starts as without a texture, and the
        # gradient reaches every texel a crop covers from the first step.
        self.planes = nn.Parameter(torch.zeros(planes, channels, h, w))
        self.decode = nn.Conv2d(channels, 3, 1)
        nn.init.zeros_(self.decode.bias)

    @property
    def channels(self) -> int:
        return int(self.planes.shape[1])

    def sample(self, u: Tensor) -> Tensor:
        """The texture summed over its planes at u [B, 3, H, W] -> [B, C, H, W]."""
        b, _, h, w = u.shape
        flat = u.permute(1, 0, 2, 3).reshape(3, 1, 1, b * h * w)          # [3, 1, 1, BHW]
        total = None
        for p in range(self.planes.shape[0]):
            a, c = PLANE_AXES[p]
            grid = torch.cat([flat[a], flat[c]], dim=0).permute(1, 2, 0)[None]  # [1,1,BHW,2]
            t = sample_planes(self.planes[p:p + 1], grid)                  # [1, C, BHW]
            total = t if total is None else total + t
        return total.reshape(self.channels, b, h, w).permute(1, 0, 2, 3)

    def forward(self, rgb: Tensor, u: Tensor) -> Tensor:
        return rgb + self.decode(self.sample(u))

    def macs_per_pixel(self) -> int:
        """4 taps x C a plane, then the 1x1 decoding to colour."""
        c = self.channels
        return 4 * c * int(self.planes.shape[0]) + 3 * c
