"""Frames from a low-resolution ray map: the geometry shared by export and runtime (numpy only).

A model exported with an upsampling factor f evaluates its network once per low-resolution pixel
and upsamples inside the graph (train/upsampler.py). Low-resolution pixel (i, j) stands for the
f x f block of frame pixels whose top-left is (f i, f j); its ray goes through the block's
centre, frame coordinates (f j + f/2, f i + f/2), which is pixel centre (j + 1/2, i + 1/2) of
the camera with every intrinsic divided by f (``lowres_camera``). A frame whose size is not a
multiple of f is rendered a little larger and cropped.

The graph's upsampler looks at most HALO low-resolution pixels beyond the one it upsamples, so a
frame rendered in horizontal bands, each given HALO extra rows on both sides and cropped
afterwards, is the same frame as one rendered whole, at a bounded memory (``bands``).
"""

from __future__ import annotations

import math

import numpy as np

from .cameras import Camera, pixel_grid, rays_for_pixels

# Low-resolution pixels the upsampler sees beyond its own: three 3x3 convolutions (1 each) and
# the bilinear base (1). Kept in the model's metadata ("upsample": {"halo": ...}).
HALO = 4


def lowres_size(width: int, height: int, factor: int) -> tuple[int, int]:
    """(w, h) of the low-resolution map that covers a width x height frame."""
    return math.ceil(width / factor), math.ceil(height / factor)


def lowres_camera(cam: Camera, factor: int) -> Camera:
    """The camera whose pixel centres are the centres of ``cam``'s factor x factor blocks."""
    w, h = lowres_size(cam.width, cam.height, factor)
    return Camera(cam.c2w, cam.fx / factor, cam.fy / factor, cam.cx / factor, cam.cy / factor,
                  w, h, cam.name)


def frame_rays(cam: Camera, factor: int, rows: tuple[int, int] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """The graph's inputs for ``cam``: low-resolution rays_o, rays_d [h, w, 3] float32, or only
    low-resolution rows [r0, r1) of them."""
    low = lowres_camera(cam, factor)
    u, v = pixel_grid(low.width, low.height)
    if rows is not None:
        u, v = u[rows[0]:rows[1]], v[rows[0]:rows[1]]
    o, d = rays_for_pixels(low, u, v)
    return o.astype(np.float32), d.astype(np.float32)


def bands(low_height: int, rows_per_band: int, halo: int = HALO
          ) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Horizontal bands of a low-resolution map: per band ((r0, r1) rows to render, (a, b) rows
    of that render to keep), so that the kept rows tile [0, low_height) exactly once."""
    if rows_per_band < 1:
        raise ValueError(f"rows per band must be >= 1, got {rows_per_band}")
    out = []
    for start in range(0, low_height, rows_per_band):
        stop = min(start + rows_per_band, low_height)
        r0, r1 = max(0, start - halo), min(low_height, stop + halo)
        out.append(((r0, r1), (start - r0, stop - r0)))
    return out
