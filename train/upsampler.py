"""Fewer network evaluations per frame: render a low-resolution ray map, upsample it in the graph.

The student evaluates one ray per f x f block of pixels (runtime/upsampling.py has the geometry)
and a small convolutional upsampler turns the low-resolution maps it renders (colour, opacity
and depth: what a NeRDF already gives per pixel, so edges in depth guide where colour may jump)
into the frame:

    x    = [rgb, opacity, log-depth scaled to the scene's near..far]          [B, 5, h, w]
    rgb' = bilinear_f(rgb) + depth_to_space_f(conv3(relu(conv2(relu(conv1(x))))))   [B, 3, fh, fw]
    depth', opacity' = bilinear_f(depth), bilinear_f(opacity)

The last convolution starts at zero, so an untrained upsampler is plain bilinear upsampling. It
costs 9 (5 C + C^2 + 3 f^2 C) multiply-adds per low-resolution pixel (C = 24, f = 4: 12 k, about
3% of a D4-W256 student's evaluation), and sees HALO low-resolution pixels around its own.

Training (``train_upsampler``) distils the frame from the full-resolution student itself: the
student renders full frames of fresh poses from the training-pose distribution (OVS) once, and
the upsampler learns to reproduce them from the student's own low-resolution maps of the same
poses; the student stays frozen. The measure that matters, PSNR against the held-out photos next
to the full-resolution student, is in the metrics.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerdf.runtime.cameras import Camera
from nerdf.runtime.metrics import psnr
from nerdf.runtime.upsampling import HALO, frame_rays, lowres_camera
from nerdf.train.evaluation import render_camera
from nerdf.train.frame_texture import (
    FrameTexture,
    surface_coords,
    texture_planes,
    texture_resolution,
)

FACTORS = (1, 2, 3, 4, 6, 8)


class Upsampler(nn.Module):
    """forward(rgb [B,3,h,w], depth [B,1,h,w], opacity [B,1,h,w]) -> the same three at f x size."""

    def __init__(self, factor: int, channels: int, near: float, far: float,
                 texture: dict | None = None) -> None:
        super().__init__()
        if factor not in FACTORS or factor < 2:
            raise ValueError(f"upsampling factor must be one of {FACTORS[1:]}, got {factor}")
        if channels < 1:
            raise ValueError(f"upsampler channels must be >= 1, got {channels}")
        self.factor = int(factor)
        self.conv1 = nn.Conv2d(5, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv3 = nn.Conv2d(channels, 3 * factor * factor, 3, padding=1)
        nn.init.zeros_(self.conv3.weight)
        nn.init.zeros_(self.conv3.bias)
        self.log_near = math.log(max(near, 1e-3))
        self.log_span = max(math.log(max(far, 1e-3)) - self.log_near, 1e-3)
        # texture: {"channels", "resolution", "planes"} of a FrameTexture read at every pixel.
        self.texture = FrameTexture(int(texture["channels"]), texture["resolution"],
                                    int(texture["planes"])) if texture else None

    def _up(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=self.factor, mode="bilinear", align_corners=False)

    def forward(self, rgb: Tensor, depth: Tensor, opacity: Tensor, surface: Tensor | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        """Low-resolution maps [B, 3 | 1 | 1, h, w] -> the same at f x size. ``surface``
        [B, 3, h, w]: the blocks' box-normalised surface points (frame_texture.surface_coords),
        needed with a texture."""
        log_depth = (torch.log(depth.clamp_min(1e-3)) - self.log_near) / self.log_span
        x = torch.cat([rgb, opacity, log_depth], dim=1)
        x = torch.relu(self.conv1(x))
        x = torch.relu(self.conv2(x))
        residual = F.pixel_shuffle(self.conv3(x), self.factor)
        out = self._up(rgb) + residual
        if self.texture is not None:
            if surface is None:
                raise ValueError("an upsampler with a texture needs the blocks' surface points")
            out = self.texture(out, self._up(surface))
        return out.clamp(0.0, 1.0), self._up(depth), self._up(opacity)

    def parameter_groups(self, texture_lr_scale: float) -> list[dict]:
        """Optimiser parameter groups with ``lr_scale`` (as Student.parameter_groups): the
        texels at ``texture_lr_scale`` x the convolutions' rate, as each is seen only by the
        crops that cover it."""
        if self.texture is None:
            return [{"params": list(self.parameters()), "lr_scale": 1.0}]
        rest = [p for p in self.parameters() if p is not self.texture.planes]
        return [{"params": rest, "lr_scale": 1.0},
                {"params": [self.texture.planes], "lr_scale": float(texture_lr_scale)}]

    def macs_per_lowres_pixel(self) -> int:
        c = self.conv1.out_channels
        texture = self.texture.macs_per_pixel() * self.factor ** 2 if self.texture else 0
        return 9 * (5 * c + c * c + c * 3 * self.factor ** 2) + texture


def render_frame(student: nn.Module, rays_o: Tensor, rays_d: Tensor) -> dict[str, Tensor]:
    """One frame from low-resolution rays [h, w, 3]: the student on every ray, then its
    upsampler -> {"rgb": [fh, fw, 3], "depth": [fh, fw], "opacity": [fh, fw]}."""
    h, w = rays_o.shape[0], rays_o.shape[1]
    o, d = rays_o.reshape(-1, 3), rays_d.reshape(-1, 3)
    out = student(o, d)
    rgb = out["rgb"].reshape(1, h, w, 3).permute(0, 3, 1, 2)
    depth = out["depth"].reshape(1, 1, h, w)
    opacity = out["opacity"].reshape(1, 1, h, w)
    surface = None
    if student.upsampler.texture is not None:
        surface = surface_coords(student, o, d, out["depth"]).t().reshape(1, 3, h, w)
    rgb, depth, opacity = student.upsampler(rgb, depth, opacity, surface)
    return {"rgb": rgb[0].permute(1, 2, 0), "depth": depth[0, 0], "opacity": opacity[0, 0]}


def _render_full(student: nn.Module, cam: Camera) -> Tensor:
    """The full-resolution student's rgb [H, W, 3] of ``cam``."""
    return torch.from_numpy(render_camera(student, cam, chunk=16384)["rgb"])


def _render_low(student: nn.Module, cam: Camera, factor: int) -> Tensor:
    """The student's low-resolution maps of ``cam``, [8, h, w] = rgb, depth, opacity and the
    surface points (frame_texture.surface_coords): a render of the camera whose pixel centres
    are ``cam``'s f x f block centres (runtime/upsampling)."""
    out = render_camera(student, lowres_camera(cam, factor), chunk=16384)
    o, d = frame_rays(cam, factor)
    depth = torch.from_numpy(out["depth"]).float()
    surface = surface_coords(student, torch.from_numpy(o).reshape(-1, 3),
                             torch.from_numpy(d).reshape(-1, 3), depth.reshape(-1))
    surface = surface.t().reshape(3, *depth.shape)
    return torch.cat([torch.from_numpy(np.concatenate([out["rgb"].transpose(2, 0, 1),
                                                       out["depth"][None],
                                                       out["opacity"][None]])).float(),
                      surface])


@dataclass
class UpsamplerConfig:
    factor: int = 4
    channels: int = 24
    frames: int = 24          # OVS poses rendered at full resolution as targets
    photos: int = 0           # training photos as targets too (their own poses, evenly spaced)
    steps: int = 400
    texture: int = 0          # channels of a FrameTexture read at every pixel (0: none)
    texture_lr_scale: float = 10.0   # the texels' learning rate as a multiple of lr
    crop: int = 16            # low-resolution crop side per sample (plus HALO on each side)
    batch: int = 8
    lr: float = 3e-3
    seed: int = 0


def train_upsampler(student: nn.Module, train_cameras: list[Camera], rig: str,
                    cfg: UpsamplerConfig, held_out=None, log=None,
                    train_images=None) -> dict:
    """Attach a trained Upsampler to ``student`` (in place) and return its metrics.

    Targets: the student's own full-resolution renders of ``cfg.frames`` OVS poses (intrinsics
    of the first training camera), and with ``cfg.photos`` > 0 that many training photos
    (``train_images`` [n, H, W, 3], evenly spaced over the training views) at their own poses:
    the real texture the student itself blurs, which the frame model may learn to restore from
    the low-resolution maps. Scored on ``held_out`` (cameras and images) when given: PSNR of
    the upsampled frame, of the full-resolution student, and their difference.
    """
    from nerdf.train.view_sampling import make_sampler

    start = time.perf_counter()
    photo_views = _photo_views(len(train_cameras), cfg.photos, train_images)  # before renders
    student.eval()
    for p in student.parameters():
        p.requires_grad_(False)
    scene = student.scene
    gen = torch.Generator().manual_seed(cfg.seed)
    sampler = make_sampler(train_cameras, rig)
    base = sampler.template
    texture = None
    if cfg.texture:
        texture = {"channels": int(cfg.texture), "planes": texture_planes(scene.kind),
                   "resolution": texture_resolution(scene.kind, base.width, base.height)}
    torch.manual_seed(cfg.seed)         # the convolutions' and the texture decoding's start
    student.upsampler = Upsampler(cfg.factor, cfg.channels, scene.near, scene.far, texture)
    student.config.upsample = cfg.factor
    student.config.upsample_channels = cfg.channels
    student.config.upsample_texture = texture
    f = cfg.factor
    lows, targets = [], []
    for _ in range(cfg.frames):
        c2w = sampler.sample(gen)
        cam = Camera(c2w, base.fx, base.fy, base.cx, base.cy, base.width, base.height)
        lows.append(_render_low(student, cam, f))
        full = _render_full(student, cam).permute(2, 0, 1)                   # [3, H, W]
        h, w = lows[-1].shape[1:]
        targets.append(F.pad(full, (0, w * f - full.shape[2], 0, h * f - full.shape[1])))
    for k in photo_views:
        lows.append(_render_low(student, train_cameras[k], f))
        photo = torch.from_numpy(np.asarray(train_images[k], np.float32)).permute(2, 0, 1)
        h, w = lows[-1].shape[1:]
        targets.append(F.pad(photo, (0, w * f - photo.shape[2], 0, h * f - photo.shape[1])))
    render_s = time.perf_counter() - start

    up = student.upsampler.train()
    for p in up.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(up.parameter_groups(cfg.texture_lr_scale), lr=cfg.lr)
    side = cfg.crop + 2 * HALO
    losses = []
    for step in range(cfg.steps):
        batch_low, batch_target = [], []
        for _ in range(cfg.batch):
            k = int(torch.randint(len(lows), (1,), generator=gen))
            low, target = lows[k], targets[k]
            h, w = low.shape[1:]
            i = int(torch.randint(max(1, h - side + 1), (1,), generator=gen))
            j = int(torch.randint(max(1, w - side + 1), (1,), generator=gen))
            crop = low[:, i:i + side, j:j + side]
            ch, cw = crop.shape[1:]
            crop = F.pad(crop, (0, side - cw, 0, side - ch))
            batch_low.append(crop)
            t = target[:, i * f:(i + side) * f, j * f:(j + side) * f]
            batch_target.append(F.pad(t, (0, side * f - t.shape[2], 0, side * f - t.shape[1])))
        x = torch.stack(batch_low)
        y = torch.stack(batch_target)
        lr = cfg.lr * (0.1 ** (step / max(1, cfg.steps)))
        for group in opt.param_groups:
            group["lr"] = lr * group["lr_scale"]
        rgb, _, _ = up(x[:, :3], x[:, 3:4], x[:, 4:5], x[:, 5:8])
        inner = slice(HALO * f, (side - HALO) * f)   # loss where the crop had all its neighbours
        loss = F.mse_loss(rgb[..., inner, inner], y[..., inner, inner])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if log and (step + 1) % max(1, cfg.steps // 4) == 0:
            log(f"upsampler step {step + 1}/{cfg.steps}: loss {np.mean(losses[-50:]):.3g}")
    up.eval()
    for p in up.parameters():
        p.requires_grad_(False)
    metrics = {"factor": f, "channels": cfg.channels, "frames": cfg.frames,
               "texture_channels": int(cfg.texture),
               "photos": int(cfg.photos), "steps": cfg.steps,
               "render_seconds": render_s, "seconds": time.perf_counter() - start,
               "final_loss": float(np.mean(losses[-50:])) if losses else None,
               "evaluations_per_pixel": 1.0 / (f * f)}
    if held_out is not None and getattr(held_out, "images", None) is not None:
        metrics.update(score_upsampled(student, held_out.cameras, held_out.images))
    return metrics


def _photo_views(n_views: int, photos: int, images) -> list[int]:
    """Indices of ``photos`` training views spread evenly over ``n_views`` (none for 0)."""
    if photos <= 0:
        return []
    if images is None or len(images) != n_views:
        raise ValueError("upsampler photos need the training images, one per training camera")
    if photos > n_views:
        raise ValueError(f"--photos {photos}: the data has {n_views} training views")
    return sorted({int(round(i)) for i in np.linspace(0, n_views - 1, photos)})


@torch.inference_mode()
def score_upsampled(student: nn.Module, cameras: list[Camera], images) -> dict:
    """Mean PSNR of the upsampled frames and of the full-resolution student on held-out views."""
    f = student.upsampler.factor
    up, full = [], []
    for cam, image in zip(cameras, images):
        image = np.asarray(image, np.float32)
        o, d = frame_rays(cam, f)
        frame = render_frame(student, torch.from_numpy(o), torch.from_numpy(d))["rgb"]
        up.append(psnr(frame[:cam.height, :cam.width].numpy(), image))
        full.append(psnr(_render_full(student, cam).numpy(), image))
    return {"psnr": float(np.mean(up)), "full_resolution_psnr": float(np.mean(full)),
            "upsampled_minus_full_db": float(np.mean(up) - np.mean(full))}

