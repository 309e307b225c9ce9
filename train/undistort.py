"""Lens undistortion of capture photos on load: the student renders pinhole views, so it must learn
from pinhole images.

Lens models (the coefficients a capture file gives, COLMAP / nerfstudio names), both evaluated by
kornia:

- Brown-Conrady radial-tangential (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV): ``k1, k2, k3,
  p1, p2``, ``kornia.geometry.calibration.distort_points``;
- Kannala-Brandt fisheye (OPENCV_FISHEYE, instant-ngp's ``is_fisheye``): ``k1..k4``,
  ``kornia.geometry.camera.distort_points_kannala_brandt``.

The undistorted image keeps the photo's size and principal point. Its focal length is the
photo's times the smallest zoom >= 1 at which every output pixel sees inside the photo, so the
output has no empty border (a pincushion or fisheye lens gives up the edge of its field of view;
a barrel lens keeps zoom 1). Each output pixel is sampled bilinearly where the lens imaged its ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.calibration import distort_points
from kornia.geometry.camera import distort_points_kannala_brandt

MAX_ZOOM = 4.0          # a lens needing more than this to fill the frame is not a photo to train on
ZOOM_STEPS = 40         # bisection steps for the zoom (far below a pixel at any size)
BORDER_SAMPLES = 256    # points per image edge checked against the photo


class UndistortError(ValueError):
    """A lens cannot be undistorted; the message names the view."""


@dataclass(frozen=True)
class Lens:
    """A photo's camera: pinhole intrinsics (pixels, centres at +0.5) and its distortion.

    Attributes:
        fx, fy, cx, cy: the pinhole part.
        width, height: the photo's size.
        coefficients: non-zero k1..k4, p1, p2.
        fisheye: Kannala-Brandt (k1..k4) rather than Brown-Conrady (k1, k2, k3, p1, p2).
        where: the view, for messages.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    coefficients: dict
    fisheye: bool
    where: str = ""

    def check(self) -> None:
        c = self.coefficients
        if self.fisheye and ("p1" in c or "p2" in c):
            raise UndistortError(f"{self.where}: a fisheye lens has no tangential terms p1/p2")
        if not self.fisheye and "k4" in c:
            raise UndistortError(f"{self.where}: k4 needs a fisheye camera_model "
                                 f"(OPENCV_FISHEYE); nerdf's radial model takes k1, k2, k3, p1, p2")

    def source_pixels(self, pixels: torch.Tensor, zoom: float) -> torch.Tensor:
        """Where the lens imaged the rays of ``pixels`` [N, 2] of the undistorted camera (this
        lens's pinhole part with focal lengths times ``zoom``): [N, 2] photo pixels."""
        c = self.coefficients
        new_fx, new_fy = self.fx * zoom, self.fy * zoom
        if self.fisheye:
            xy = torch.stack([(pixels[:, 0] - self.cx) / new_fx,
                              (pixels[:, 1] - self.cy) / new_fy], dim=-1)
            params = torch.tensor([self.fx, self.fy, self.cx, self.cy,
                                   c.get("k1", 0.0), c.get("k2", 0.0), c.get("k3", 0.0),
                                   c.get("k4", 0.0)], dtype=pixels.dtype)
            return distort_points_kannala_brandt(xy, params.expand(len(xy), 8))
        K = torch.tensor([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
                         dtype=pixels.dtype)
        new_K = K.clone()
        new_K[0, 0], new_K[1, 1] = new_fx, new_fy
        dist = torch.tensor([c.get("k1", 0.0), c.get("k2", 0.0), c.get("p1", 0.0),
                             c.get("p2", 0.0), c.get("k3", 0.0)], dtype=pixels.dtype)
        return distort_points(pixels, K, dist, new_K=new_K)


def _border(width: int, height: int) -> torch.Tensor:
    """Points along the four edges of a width x height image (pixel-centre convention)."""
    t = torch.linspace(0.0, 1.0, BORDER_SAMPLES, dtype=torch.float64)
    xs, ys = 0.5 + t * (width - 1), 0.5 + t * (height - 1)
    left, right = torch.full_like(ys, 0.5), torch.full_like(ys, width - 0.5)
    top, bottom = torch.full_like(xs, 0.5), torch.full_like(xs, height - 0.5)
    return torch.cat([torch.stack([xs, top], -1), torch.stack([xs, bottom], -1),
                      torch.stack([left, ys], -1), torch.stack([right, ys], -1)])


def _inside(lens: Lens, zoom: float) -> bool:
    src = lens.source_pixels(_border(lens.width, lens.height), zoom)
    return bool(torch.isfinite(src).all() and (src[:, 0] >= 0).all()
                and (src[:, 0] <= lens.width).all() and (src[:, 1] >= 0).all()
                and (src[:, 1] <= lens.height).all())


def fill_zoom(lens: Lens) -> float:
    """The smallest zoom >= 1 at which the undistorted image's border lies inside the photo."""
    lens.check()
    if _inside(lens, 1.0):
        return 1.0
    lo, hi = 1.0, MAX_ZOOM
    if not _inside(lens, hi):
        raise UndistortError(f"{lens.where}: the lens {lens.coefficients} leaves no pinhole view "
                             f"inside the photo even at {MAX_ZOOM:g}x zoom; check its "
                             f"coefficients, or pass --ignore-distortion to train on the photos "
                             f"as they are")
    for _ in range(ZOOM_STEPS):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _inside(lens, mid) else (mid, hi)
    return hi


def undistort_image(image: np.ndarray, lens: Lens, zoom: float) -> np.ndarray:
    """[H, W, C] photo -> [H, W, C] pinhole image of focal (fx, fy) * zoom, same principal point."""
    h, w = image.shape[:2]
    if (w, h) != (lens.width, lens.height):
        raise UndistortError(f"{lens.where}: image is {w}x{h}, the lens was given for "
                             f"{lens.width}x{lens.height}")
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5,
                          torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    src = lens.source_pixels(torch.stack([u.reshape(-1), v.reshape(-1)], -1), zoom)
    # grid_sample with align_corners=False puts -1 and 1 on the outer pixel edges, i.e. at pixel
    # coordinates 0 and W in our +0.5-centre convention.
    grid = torch.stack([2.0 * src[:, 0] / w - 1.0, 2.0 * src[:, 1] / h - 1.0], -1)
    grid = grid.reshape(1, h, w, 2).float()
    img = torch.from_numpy(np.ascontiguousarray(image, np.float32)).permute(2, 0, 1)[None]
    out = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0].permute(1, 2, 0).numpy()
