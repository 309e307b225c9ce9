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

With ``shading_slabs`` K (a student with baked slab colours, ``--vm-colour slabs``) the frame's
texture comes from the pixels themselves: each pixel composites its block's K brightest slabs at
its own ray (``slab_shading``), and the blocks' colour only adds what the slabs miss,

    rgb' = shade_px + bilinear_f(rgb - shade_block) + depth_to_space_f(conv3(...)).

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
                 texture: dict | None = None, shading_slabs: int = 0) -> None:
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
        # shading_slabs k > 0: every frame pixel is shaded with the baked slab colours of the k
        # slabs its block's ray found the most light in (``slab_shading``); the student's
        # low-resolution colour then only carries what the slabs miss, which is smooth.
        if shading_slabs < 0:
            raise ValueError(f"upsampler shading slabs must be >= 0, got {shading_slabs}")
        self.shading_slabs = int(shading_slabs)

    def _up(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=self.factor, mode="bilinear", align_corners=False)

    def forward(self, rgb: Tensor, depth: Tensor, opacity: Tensor, surface: Tensor | None = None,
                shading: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Low-resolution maps [B, 3 | 1 | 1, h, w] -> the same at f x size. ``surface``
        [B, 3, h, w]: the blocks' box-normalised surface points (frame_texture.surface_coords),
        needed with a texture. ``shading``: the slab shading of the blocks' rays [B, 3, h, w]
        and of the frame's pixels [B, 3, fh, fw] (``slab_shading``); the frame is then

            rgb' = shade_px + bilinear_f(rgb - shade_block) + depth_to_space_f(conv(...)),

        the pixels' own texture plus the student's smooth correction of it."""
        log_depth = (torch.log(depth.clamp_min(1e-3)) - self.log_near) / self.log_span
        x = torch.cat([rgb, opacity, log_depth], dim=1)
        x = torch.relu(self.conv1(x))
        x = torch.relu(self.conv2(x))
        residual = F.pixel_shuffle(self.conv3(x), self.factor)
        if shading is not None:
            out = shading[1] + self._up(rgb - shading[0]) + residual
        else:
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
    shading = None
    if student.upsampler.shading_slabs:
        shading = slab_shading(student, rays_o, rays_d, out["slab_weights"],
                               student.upsampler.shading_slabs, student.upsampler.factor)
    rgb, depth, opacity = student.upsampler(rgb, depth, opacity, surface, shading)
    return {"rgb": rgb[0].permute(1, 2, 0), "depth": depth[0, 0], "opacity": opacity[0, 0]}


def pixel_rays(rays_o: Tensor, rays_d: Tensor, factor: int) -> tuple[Tensor, Tensor]:
    """The frame pixels' rays [fh, fw, 3] from its blocks' rays [h, w, 3]: a pinhole camera's unnormalised directions are linear in the pixel coordinates, and block
    (i, j)'s ray passes through pixel coordinates (f j + f/2, f i + f/2)
    (runtime/upsampling.py), so pixel (y, x) has the direction at block coordinates
    ((x + 1/2) / f - 1/2, (y + 1/2) / f - 1/2), exactly, border pixels included. A map a
    single block high (or wide) has no step along that axis: its pixels take the block's ray
    there."""
    h, w = rays_d.shape[0], rays_d.shape[1]
    f = float(factor)
    # Slices and a sum rather than rays_d[1, 0]: a map one block wide or high (a probe frame)
    # has an empty slice there, whose sum is zero, so its pixels take the block's ray.
    step_x = (rays_d[:1, 1:2] - rays_d[:1, :1]).sum((0, 1))                      # [3]
    step_y = (rays_d[1:2, :1] - rays_d[:1, :1]).sum((0, 1))
    xs = (torch.arange(w * factor, dtype=rays_d.dtype, device=rays_d.device) + 0.5) / f - 0.5
    ys = (torch.arange(h * factor, dtype=rays_d.dtype, device=rays_d.device) + 0.5) / f - 0.5
    d = rays_d[0, 0] + ys[:, None, None] * step_y + xs[None, :, None] * step_x   # [fh, fw, 3]
    return rays_o[0, 0].expand_as(d), d


def slab_shading(student: nn.Module, rays_o: Tensor, rays_d: Tensor, slab_weights: Tensor,
                 slabs: int, factor: int) -> tuple[Tensor, Tensor]:
    """(blocks' shading [1, 3, h, w], pixels' shading [1, 3, fh, fw]) with the student's baked
    slab colours (teacher_features.TeacherFieldGrid.shade_slabs): each block's ray keeps the k
    slabs of largest weight (``slab_weights`` [h w, S], its own read), and every pixel of the
    block composites those k slabs at its own ray, front to back: the light's depth and the
    texture are the pixel's, only the choice of slabs is the block's."""
    h, w = rays_o.shape[0], rays_o.shape[1]
    k = min(int(slabs), slab_weights.shape[1])
    top_w, top = torch.topk(slab_weights, k, dim=-1)
    top = torch.sort(top, dim=-1).values                                         # [h w, k]
    # The light the block's other slabs hold is lent to its k slabs' colour (a fuzzy surface
    # spreads over several slabs of one texture): the block's total over its k slabs' share.
    gain = slab_weights.sum(-1, keepdim=True) / torch.clamp(top_w.sum(-1, keepdim=True),
                                                            min=1e-6)            # [h w, 1]
    grid = student.grid
    o_s, d_s = student.rayspace(rays_o.reshape(-1, 3), rays_d.reshape(-1, 3))
    block = grid.shade_slabs(o_s, d_s, top, student.background, gain)
    # Nearest: pixel (y, x) takes block (y // f, x // f)'s slabs and gain.
    up = torch.cat([top.float(), gain], dim=-1).t().reshape(1, k + 1, h, w)
    up = F.interpolate(up, scale_factor=factor, mode="nearest")[0].reshape(k + 1, -1).t()
    po, pd = pixel_rays(rays_o, rays_d, factor)
    po_s, pd_s = student.rayspace(po.reshape(-1, 3), pd.reshape(-1, 3))
    pixels = grid.shade_slabs(po_s, pd_s, up[:, :k].long(), student.background, up[:, k:])
    return (block.t().reshape(1, 3, h, w),
            pixels.t().reshape(1, 3, h * factor, w * factor))


def _render_full(student: nn.Module, cam: Camera) -> Tensor:
    """The full-resolution student's rgb [H, W, 3] of ``cam``."""
    return torch.from_numpy(render_camera(student, cam, chunk=16384)["rgb"])


def _render_low(student: nn.Module, cam: Camera, factor: int) -> tuple[Tensor, Tensor | None]:
    """The student's low-resolution maps of ``cam``, [8, h, w] = rgb, depth, opacity and the
    surface points (frame_texture.surface_coords): a render of the camera whose pixel centres
    are ``cam``'s f x f block centres (runtime/upsampling). With slab shading, from the same
    render, the blocks' shading goes beside them ([11, h, w]) and the pixels' [3, fh, fw] is
    returned too (else None)."""
    weights = []

    def render(o: Tensor, d: Tensor) -> dict[str, Tensor]:
        out = student(o, d)
        if "slab_weights" in out:
            weights.append(out["slab_weights"])
        return out
    out = render_camera(render, lowres_camera(cam, factor), chunk=16384)
    o, d = (torch.from_numpy(a) for a in frame_rays(cam, factor))
    depth = torch.from_numpy(out["depth"]).float()
    surface = surface_coords(student, o.reshape(-1, 3), d.reshape(-1, 3), depth.reshape(-1))
    surface = surface.t().reshape(3, *depth.shape)
    low = torch.cat([torch.from_numpy(np.concatenate([out["rgb"].transpose(2, 0, 1),
                                                      out["depth"][None],
                                                      out["opacity"][None]])).float(),
                     surface])
    if not student.upsampler.shading_slabs:
        return low, None
    block, pixels = slab_shading(student, o, d, torch.cat(weights),
                                 student.upsampler.shading_slabs, factor)
    return torch.cat([low, block[0]]), pixels[0]


@dataclass
class UpsamplerConfig:
    factor: int = 4
    channels: int = 24
    frames: int = 24          # OVS poses rendered at full resolution as targets
    photos: int = 0           # training photos as targets too (their own poses, evenly spaced)
    steps: int = 400
    texture: int = 0          # channels of a FrameTexture read at every pixel (0: none)
    texture_lr_scale: float = 10.0   # the texels' learning rate as a multiple of lr
    shading_slabs: int = 0    # pixels shaded with the slab colours of this many slabs (0: off)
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

    if cfg.shading_slabs and not student.has_slab_colour():
        raise ValueError("--shading-slabs shades pixels with baked slab colours: the student "
                         "must be trained with --vm-colour slabs")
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
    student.upsampler = Upsampler(cfg.factor, cfg.channels, scene.near, scene.far, texture,
                                  cfg.shading_slabs)
    student.config.upsample = cfg.factor
    student.config.upsample_channels = cfg.channels
    student.config.upsample_texture = texture
    student.config.upsample_shading_slabs = int(cfg.shading_slabs)
    f = cfg.factor
    lows, targets = [], []
    def add_target(cam: Camera, image: Tensor) -> None:
        """Low maps [8 (+3), h, w] and the padded target [3 (+3), fh, fw] of one view; with
        shading, the blocks' and the pixels' slab shading go beside them."""
        low, pixels = _render_low(student, cam, f)
        h, w = low.shape[1:]
        target = F.pad(image, (0, w * f - image.shape[2], 0, h * f - image.shape[1]))
        if pixels is not None:
            target = torch.cat([target, pixels])
        lows.append(low)
        targets.append(target)

    for _ in range(cfg.frames):
        c2w = sampler.sample(gen)
        cam = Camera(c2w, base.fx, base.fy, base.cx, base.cy, base.width, base.height)
        add_target(cam, _render_full(student, cam).permute(2, 0, 1))            # [3, H, W]
    for k in photo_views:
        photo = torch.from_numpy(np.asarray(train_images[k], np.float32)).permute(2, 0, 1)
        add_target(train_cameras[k], photo)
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
        shading = (x[:, 8:11], y[:, 3:6]) if cfg.shading_slabs else None
        rgb, _, _ = up(x[:, :3], x[:, 3:4], x[:, 4:5], x[:, 5:8], shading)
        inner = slice(HALO * f, (side - HALO) * f)   # loss where the crop had all its neighbours
        loss = F.mse_loss(rgb[..., inner, inner], y[:, :3, inner, inner])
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

