"""The teacher's density integrated over slabs of NDC depth, and optionally each slab's colour.

Forward-facing (NDC) rays all cross the same slabs of z, so a vm student
(train/teacher_features.py) can read S segments of a ray from tables baked once per slab and
(x, y) texel instead of sampling the density at many path points: a thin surface between points
is still counted, and a segment costs 5 taps of two 1-D tables. With slab colours
(``--vm-colour slabs``) the tables also hold each slab's colour as the reference view sees it,
a multiplane image of the teacher that the frame models shade their pixels with
(train/upsampler.slab_shading).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from nerdf.train.grid_teacher import linear_corners

# A slab's optical depth is held at this: light past it is below exp(-30) of what entered (the
# ray is opaque there either way), and bounded values stay exact enough in fp16 tables.
MAX_SLAB_DEPTH = 30.0
# log(D + floor) is what the slab table holds, and what is interpolated between texels.
LOG_DEPTH_FLOOR = 1e-4
# How a ray's segments are read (DensityIntegral.segments): the depth the slab's light comes
# from is Z_n at the texel nearest the ray's (x, y) at the segment's middle (one tap), then log
# D_n is interpolated at the ray's (x, y) at that depth (four taps): 5 gathers a segment. The
# first version read both tables bilinearly at the middle and again at the depth found (16
# gathers). Horns views 0 and 4, a trained 48-segment student: 26.10 dB that way, 26.04 this
# way, at 1.53x the frame rate (0.403 -> 0.617 FPS, 504x378, 2 threads); BENCHMARKS.md issue
# 24. Without the second read (D at the middle): -0.5 dB (S = 32, untrained; far views drift 5
# texels a slab).


def _ray_xy(o_s: Tensor, d_s: Tensor, s_at: Tensor, inv_box: tuple[float, ...]
            ) -> tuple[Tensor, Tensor]:
    """A ray's (x, y) in box coordinates (clamped to [-1, 1]) at s_at [R or 1, S]: two [R, S]."""
    return tuple(torch.clamp((o_s[:, a:a + 1] + s_at * d_s[:, a:a + 1]) * inv_box[a], -1.0, 1.0)
                 for a in (0, 1))


class DensityIntegral(nn.Module):
    """The teacher's density integrated over S slabs of NDC depth, on the density tables' (x, y)
    nodes; ``segments`` reads a ray's S segments from it.

    In NDC every ray is o + s d with o_z = -1 and d_z = 2 (``runtime.cameras.ndc_rays``), so the
    ray's segment [n / S, (n + 1) / S] of s is the same slab z in [z_n, z_n+1] for every ray,
    z_n = -1 + 2 n / S (model space). Per slab and (x, y) node the tables hold

        D_n(x, y) = int_{z_n}^{z_n+1} sigma(x, y, z) dz                  the slab's optical depth
        Z_n(x, y) = int w z dz / int w dz,  w(z) = sigma(z) exp(-int_{z_n}^{z} sigma)
                                                  the depth the slab's light comes from

    (trapezoids at twice the density tables' z rate; D_n held at MAX_SLAB_DEPTH; Z_n the slab's
    middle where it is empty). A segment then carries the optical depth tau_n = D_n(x, y)
    |d| / |d_z|, read where the ray crosses the slab's light: Z_n is looked up at the texel
    nearest the ray at the segment's middle, and D_n at the ray's (x, y) at that depth. That is
    exact for a ray along z, and for a slanted one it finds where the ray meets a thin surface
    (far views of horns drift 5 texels a slab at S = 32). However thin a surface inside the
    slab, it is counted: S segments see what S point samples miss between them (horns needed
    128 samples). Z_n is where the appearance is read: the front of what the slab holds, as the
    light sees it, not the mean of everything in it. A segment is 5 taps of two 1-D tables,
    where a point sample is 8 taps of one for each of its density components.

    Args:
        res_xy: [X, Y] nodes (>= 2 each), the density tables' own; n_segments: S (>= 1).
            ``bake`` fills the tables, buffers kept out of checkpoints (rebuilt from the density
            tables, which are in them).
    """

    def __init__(self, res_xy: list[int], n_segments: int, colour: bool = False) -> None:
        super().__init__()
        self.res_xy = [int(r) for r in res_xy]
        self.n_segments = int(n_segments)
        x, y = self.res_xy
        # Slab colours (``bake_colour``): rows (log D_n, C_n rgb), so that one Gather index
        # fetches a tap's depth and colour together (onnxruntime's Gather costs about the same
        # per index for 1 or 4 values). None without: the appearance is then read at the
        # surface (TeacherFieldGrid).
        self.register_buffer("shade_table", torch.zeros(self.n_segments * y * x, 4)
                             if colour else None, persistent=False)
        # Rows (n * Y + j) * X + i: the rays of a frame read neighbouring rows of each slab.
        # Two 1-D tables rather than one [V, 2]: onnxruntime weights a [P] gather by a [P]
        # weight much faster than it broadcasts [P, 2] * [P, 1]. log(D + LOG_DEPTH_FLOOR) is
        # stored, so the graph takes no logarithm per tap.
        self.register_buffer("log_d_table", torch.full((self.n_segments * y * x,),
                                                       math.log(LOG_DEPTH_FLOOR)),
                             persistent=False)
        self.register_buffer("z_table", torch.zeros(self.n_segments * y * x), persistent=False)

    def slab_depths(self) -> Tensor:
        """D_n at every node, [S * Y * X] (rows as the tables)."""
        return torch.exp(self.log_d_table) - LOG_DEPTH_FLOOR

    def slab_edges(self) -> Tensor:
        """z_n, n = 0..S: the slabs' edges in model space (NDC z)."""
        return -1.0 + 2.0 * torch.arange(self.n_segments + 1, dtype=torch.float64) / \
            self.n_segments

    def _node_plane(self) -> Tensor:
        """The (x, y) nodes of the tables in [-1, 1], [Y X, 2], row-major (row y, column x)."""
        x, y = self.res_xy
        yy, xx = torch.meshgrid(torch.linspace(-1.0, 1.0, y), torch.linspace(-1.0, 1.0, x),
                                indexing="ij")
        return torch.stack([xx.reshape(-1), yy.reshape(-1)], dim=-1)

    @torch.no_grad()
    def bake(self, sigma: Any, inv_box_z: float, z_nodes: int, sigma_on_nodes: Any = None
             ) -> None:
        """Fill the tables from ``sigma(u [P, 3] in [-1, 1]) -> [P]`` (density per model-space
        unit length; u = model * inv_box, clamped to the box as every lookup is), integrating
        each slab at twice the rate of ``z_nodes`` nodes over the box's z.

        ``sigma_on_nodes(u_z) -> [Y X]``, when given, is the same density at every (x, y) node
        at height u_z in one call (a VM grid's ``sum_on_xy_nodes``: horns' bake 50 s -> 4 s on
        one thread); the points are then never built."""
        x, y = self.res_xy
        plane = None if sigma_on_nodes is not None else self._node_plane()
        edges = self.slab_edges()
        slab_nodes = (z_nodes - 1) * inv_box_z * float(edges[1] - edges[0]) / 2.0
        steps = max(2, 2 * math.ceil(slab_nodes))
        d_rows = self.log_d_table.view(self.n_segments, y * x)
        z_rows = self.z_table.view(self.n_segments, y * x)
        for n in range(self.n_segments):
            zs = torch.linspace(float(edges[n]), float(edges[n + 1]), steps + 1)
            h = float(zs[1] - zs[0])
            depth = torch.zeros(y * x)          # int sigma dz so far inside the slab
            light = torch.zeros(y * x)          # int w dz, w = sigma exp(-depth)
            light_z = torch.zeros(y * x)        # int w z dz
            previous = None
            for q, z in enumerate(zs.tolist()):
                u_z = min(1.0, max(-1.0, z * inv_box_z))
                here = (sigma_on_nodes(u_z).reshape(y * x) if sigma_on_nodes is not None else
                        sigma(torch.cat([plane, torch.full((y * x, 1), u_z)], dim=-1))).float()
                trapezoid = 0.5 * h if q in (0, steps) else h
                if previous is not None:
                    depth_at = depth + 0.5 * (previous + here) * h
                else:
                    depth_at = depth
                w = here * torch.exp(-depth_at)
                light += trapezoid * w
                light_z += trapezoid * w * z
                depth, previous = depth_at, here
            middle = 0.5 * float(edges[n] + edges[n + 1])
            z_rows[n] = torch.where(light > 1e-9, light_z / torch.clamp(light, min=1e-9),
                                    torch.full_like(light, middle))
            d_rows[n] = torch.log(torch.clamp(depth, max=MAX_SLAB_DEPTH) + LOG_DEPTH_FLOOR)

    def segments(self, o_s: Tensor, d_s: Tensor, inv_box: tuple[float, ...]
                 ) -> tuple[Tensor, Tensor]:
        """Optical depth and light depth of NDC rays' S segments.

        Args:
            o_s, d_s: [R, 3] model-space (NDC) rays, o_z = -1 and d_z = 2.
            inv_box: (1 / box_x, 1 / box_y, 1 / box_z), model space to [-1, 1].
        Returns:
            (tau [R, S] >= 0, s_c [R, S]: the s at which each segment's light comes from (Z_n
            on the ray), its middle where it holds no density).
        """
        tau, s_c, _ = self.read(o_s, d_s, inv_box)
        return tau, s_c

    def read(self, o_s: Tensor, d_s: Tensor, inv_box: tuple[float, ...],
             slabs: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
        """``segments`` and, with slab colours, each segment's colour read with its D, channels
        first: (tau, s_c, colours [3, R, S] or None). ``slabs`` [R, k] (long, ascending): read
        only those slabs of each ray (then S = k)."""
        steps = torch.arange(self.n_segments, device=o_s.device)[None] if slabs is None \
            else slabs                                                           # [1 | R, S]
        middle = (steps.to(o_s.dtype) + 0.5) / self.n_segments
        # Where the light comes from, first; then the optical depth where the ray crosses that
        # depth: a slanted ray meets a thin surface at that (x, y), not at the middle's.
        s_c = self._light_depth(o_s, d_s, steps, middle, inv_box)
        depth, colours = self._depth_at(o_s, d_s, steps, s_c, inv_box)
        d_norm = torch.sqrt((d_s * d_s).sum(-1, keepdim=True))
        tau = depth * (d_norm / torch.clamp(torch.abs(d_s[:, 2:3]), min=1e-6))
        return tau, s_c, colours

    @staticmethod
    def slab_colour(weights: Tensor, colours: Tensor) -> Tensor:
        """The slabs' colours composited along rays: sum_n w_n C_n(x_n, y_n), [R, 3].

        Args:
            weights: [R, S] compositing weights of the segments.
            colours: ``read``'s [3, R, S], channels first: the weights then broadcast along
                the leading axis, which onnxruntime does at the rate of a same-shape product
                (along the last one it was 16x slower, and a batched [1, S] x [S, 3] MatMul
                5x; measured, 1 thread).
        """
        return (colours * weights[None]).sum(-1).t()

    @torch.no_grad()
    def bake_colour(self, colour: Any, inv_box_z: float, min_depth: float = 1e-3,
                    chunk: int = 1 << 16) -> None:
        """Fill the slab colours from ``colour(u [P, 3] in [-1, 1]) -> [P, 3]`` read at each
        slab's light depth Z_n (after ``bake``): C_n(x, y) = colour(x, y, Z_n(x, y)).

        Only texels whose slab holds light (D_n > min_depth) are coloured; an empty texel takes
        the mean of its coloured neighbours, weighted by their opacity, so that the bilinear
        read at a surface's edge does not mix in a colour nobody sees (zero where none is).
        """
        x, y = self.res_xy
        plane = self._node_plane()
        depths = self.slab_depths().view(self.n_segments, y * x)
        z_rows = self.z_table.view(self.n_segments, y * x)
        self.shade_table[:, 0] = self.log_d_table
        table = self.shade_table[:, 1:].view(self.n_segments, y * x, 3)
        for n in range(self.n_segments):
            lit = torch.nonzero(depths[n] > min_depth)[:, 0]
            rgb = torch.zeros(y * x, 3)
            for start in range(0, lit.numel(), chunk):
                idx = lit[start:start + chunk]
                u_z = torch.clamp(z_rows[n, idx] * inv_box_z, -1.0, 1.0)[:, None]
                rgb[idx] = colour(torch.cat([plane[idx], u_z], dim=-1)).float()
            alpha = (1.0 - torch.exp(-depths[n])) * (depths[n] > min_depth)
            kernel = torch.ones(1, 1, 3, 3)
            weight = F.conv2d(alpha.view(1, 1, y, x), kernel, padding=1)[0, 0].reshape(-1)
            spread = F.conv2d((rgb * alpha[:, None]).t().reshape(3, 1, y, x), kernel,
                              padding=1)[:, 0].reshape(3, -1).t()
            fill = spread / torch.clamp(weight, min=1e-12)[:, None]
            table[n] = torch.where((depths[n] > min_depth)[:, None], rgb, fill)

    def _light_depth(self, o_s: Tensor, d_s: Tensor, steps: Tensor, s_at: Tensor,
                     inv_box: tuple[float, ...]) -> Tensor:
        """Where each slab's light comes from, as s [R, S]: Z_n of the texel nearest the ray's
        (x, y) at s_at [1 | R, S], one tap a segment; steps [1 | R, S] are the slabs n."""
        r, s_n = o_s.shape[0], steps.shape[1]
        x, y = self.res_xy
        ux, uy = _ray_xy(o_s, d_s, s_at, inv_box)
        i = torch.round((ux + 1.0) * (0.5 * (x - 1))).long()
        j = torch.round((uy + 1.0) * (0.5 * (y - 1))).long()
        z_c = self.z_table[(steps * (x * y) + j * x + i).reshape(-1)].reshape(r, s_n)
        first, total = steps.to(o_s.dtype), self.n_segments
        return (first + torch.clamp((z_c - (-1.0 + 2.0 * first / total)) * (total / 2.0), 0.0,
                                    1.0)) / total

    def _depth_at(self, o_s: Tensor, d_s: Tensor, steps: Tensor, s_at: Tensor,
                  inv_box: tuple[float, ...]) -> tuple[Tensor, Tensor | None]:
        """Every slab's D [R, S] at the ray's (x, y) at s_at [R, S] and, with slab colours, its
        colour there, [3, R, S] (else None). log D is interpolated, not
        D: across a silhouette the opacity then falls within the texel, as the teacher's
        interpolated raw density does, instead of smearing over it."""
        r, s_n = o_s.shape[0], s_at.shape[1]
        x, y = self.res_xy
        ux, uy = _ray_xy(o_s, d_s, s_at, inv_box)
        (i0, i1, fx), (j0, j1, fy) = linear_corners(ux.reshape(-1), x), \
            linear_corners(uy.reshape(-1), y)
        slab = (steps * (x * y)).expand(r, s_n).reshape(-1)                    # [R S]
        taps = [(slab + j * x + i, wy * wx) for j, wy in ((j0, 1 - fy), (j1, fy))
                for i, wx in ((i0, 1 - fx), (i1, fx))]
        colours = None
        if self.shade_table is None:
            log_depth = None
            for row, weight in taps:
                term = self.log_d_table[row] * weight
                log_depth = term if log_depth is None else log_depth + term
        else:
            # One Gather of the four taps' (log D, rgb) rows, turned channels-first
            # [4, 4 taps, R S] so that the taps' weights broadcast along the leading axis (the
            # taps side by side, [R S, 4] indices, made the frame 0.66x as fast: the transpose).
            rows = torch.stack([row for row, _ in taps])                       # [4, R S]
            weights = torch.stack([weight for _, weight in taps])              # [4, R S]
            values = (self.shade_table[rows].permute(2, 0, 1) * weights[None]).sum(1)
            log_depth, colours = values[0], values[1:].reshape(3, r, s_n)
        depth = torch.clamp(torch.exp(log_depth.reshape(r, s_n)) - LOG_DEPTH_FLOOR, min=0.0)
        return depth, colours
