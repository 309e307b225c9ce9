"""Teachers: radiance fields the student is distilled from, all rendering in the student's ray space.

A teacher answers world rays (the loaded frame) with composited colour, depth and opacity, plus the
model-space sample positions s [R, M] it used and its density per unit s there (the volume density
constraint compares the student's density with it after normalising both along the ray).

Three kinds:
- ``AnalyticTeacher``: a closed-form field (the built-in scenes) living in its own file frame.
- ``grid_teacher.GridTeacher``: a factorised feature grid trained from posed images (fast on CPU).
- ``nerf_teacher.NerfTeacher``: the vanilla NeRF MLP with hierarchical sampling.

Quadrature convention shared by all of them: samples s_j in [0, 1] (bin centres, or jittered
inside their bins), each owning the interval between the midpoints to its neighbours, with the
first interval starting at s = 0 and the last ending at s = 1 (``interval_edges``). For bin centres
the intervals are exactly the bins [j/M, (j+1)/M]. No 1e10 "infinite" last interval anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from nerdf.runtime.contract import SceneInfo
from nerdf.train import compositing as comp
from nerdf.train.encoding import stratified_s
from nerdf.train.rayspace import RaySpace


class TeacherError(ValueError):
    """A teacher specification or input is invalid; the message names the file or argument."""


@dataclass
class TeacherRender:
    """What a teacher returns for R rays sampled at M positions.

    Attributes:
        rgb: [R, 3] composited over scene.background.
        depth: [R] world ray parameter t (point = o + t d), as the student's depth: sum_j w_j t_j
            plus (1 - opacity) times t of the last sample.
        opacity: [R] sum of the compositing weights.
        s: [R, M] model-space sample positions in [0, 1], increasing along each ray.
        sigma_s: [R, M] density per unit s at those samples (alpha_j = 1 - exp(-sigma_s_j ds_j)).
    """

    rgb: Tensor
    depth: Tensor
    opacity: Tensor
    s: Tensor
    sigma_s: Tensor


@runtime_checkable
class Teacher(Protocol):
    """Anything that renders world rays of ``scene`` (no gradients needed)."""

    scene: SceneInfo

    def render(self, rays_o: Tensor, rays_d: Tensor) -> TeacherRender:  # pragma: no cover
        ...


# ----------------------------------------------------------------------------------------------
# Shared quadrature helpers


def render_in_chunks(render_fn, rays_o, rays_d, chunk: int) -> TeacherRender:
    """Run ``render_fn(o, d) -> dict`` over chunks of world rays [R, 3] and join the pieces."""
    rays_o = torch.as_tensor(rays_o, dtype=torch.float32)
    rays_d = torch.as_tensor(rays_d, dtype=torch.float32)
    outs = [render_fn(rays_o[i:i + chunk], rays_d[i:i + chunk])
            for i in range(0, rays_o.shape[0], chunk)]
    return TeacherRender(*(torch.cat([o[k] for o in outs]) for k in
                           ("rgb", "depth", "opacity", "s", "sigma_s")))


def sample_s(n_rays: int, n_samples: int, stratified: bool, generator: torch.Generator | None = None,
             device=None, dtype=torch.float32) -> Tensor:
    """Sample positions in s: bin centres (j + 0.5) / M, or one uniform draw inside each bin.

    Returns:
        [n_rays, n_samples], increasing along each row.
    """
    s = stratified_s(n_rays, n_samples, stratified, generator, device=device, dtype=dtype)
    return s.expand(n_rays, n_samples)


def interval_edges(s: Tensor) -> Tensor:
    """Edges of the quadrature intervals owned by sorted samples s.

    Args:
        s: [R, M] increasing positions in [0, 1].
    Returns:
        [R, M + 1]: 0, the midpoints between neighbours, 1.
    """
    mid = 0.5 * (s[:, 1:] + s[:, :-1])
    return torch.cat([torch.zeros_like(s[:, :1]), mid, torch.ones_like(s[:, :1])], dim=-1)


def interval_lengths(s: Tensor) -> Tensor:
    """ds of each sample's interval (see ``interval_edges``). [R, M] -> [R, M]."""
    edges = interval_edges(s)
    return edges[:, 1:] - edges[:, :-1]


def _as_tensor(x, ref: Tensor | None = None) -> Tensor:
    if torch.is_tensor(x):
        return x.float()
    return torch.as_tensor(np.asarray(x, np.float32))


# ----------------------------------------------------------------------------------------------
# Analytic teacher


class AnalyticTeacher:
    """A closed-form field (``query(x [N,3], d [N,3]) -> (sigma [N], rgb [N,3])`` in its own file
    frame, world units) rendered along the student's model-space samples.

    Args:
        field: the analytic field (e.g. ``nerdf.train.scene_field.AnalyticField``).
        scene: the loaded scene the student is trained in.
        world_from_file: [4, 4] similarity, x_loaded = world_from_file @ x_file.
        n_samples: M samples per ray in s.
        stratified: jitter samples inside their bins (needs ``generator`` in ``render`` to be
            reproducible) instead of bin centres.

    The ray is mapped into the file frame as x_file = R^T (x - T) / c, d_file = R^T d / c, so the
    ray parameter t is the same in both frames. Samples in s map to t through ``RaySpace.t_of_s``;
    the optical depth of a sample is sigma_file * |d_file| * (t_{j+1/2} - t_{j-1/2}) with interval
    edges mapped through t_of_s too (for NDC the edge s = 1 is capped just below 1 by t_of_s, so
    the last interval is long but finite).
    """

    def __init__(self, field, scene: SceneInfo, world_from_file: np.ndarray | None = None,
                 n_samples: int = 256, stratified: bool = False) -> None:
        if int(n_samples) < 1:
            raise TeacherError(f"AnalyticTeacher: n_samples must be >= 1, got {n_samples}")
        m = np.eye(4) if world_from_file is None else np.asarray(world_from_file, np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise TeacherError("AnalyticTeacher: world_from_file must be a finite 4x4 matrix")
        a = m[:3, :3]
        scale = float(np.cbrt(np.linalg.det(a)))
        if not scale > 0:
            raise TeacherError("AnalyticTeacher: world_from_file must have a positive scale")
        rot = a / scale
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4):
            raise TeacherError("AnalyticTeacher: world_from_file is not a similarity "
                               "(rotation block is not a scaled rotation)")
        self.field = field
        self.scene = scene
        self.n_samples = int(n_samples)
        self.stratified = bool(stratified)
        self.rayspace = RaySpace(scene)
        # file_from_world applied to points: x_file = A x + b with A = R^T / c, b = -R^T T / c.
        self._a = torch.tensor(rot.T / scale, dtype=torch.float32)
        self._b = torch.tensor(-(rot.T @ m[:3, 3]) / scale, dtype=torch.float32)
        self.file_scale = scale          # loaded units per file unit
        self._background = torch.tensor(scene.background, dtype=torch.float32)

    def render(self, rays_o: Tensor, rays_d: Tensor, generator: torch.Generator | None = None,
               chunk: int = 4096) -> TeacherRender:
        """World rays [R, 3] -> TeacherRender with M = n_samples samples per ray."""
        rays_o, rays_d = _as_tensor(rays_o), _as_tensor(rays_d)
        if rays_o.dim() != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
            raise TeacherError(f"AnalyticTeacher.render: rays_o and rays_d must both be [R, 3], "
                               f"got {tuple(rays_o.shape)} and {tuple(rays_d.shape)}")
        parts = [self._render_chunk(rays_o[i:i + chunk], rays_d[i:i + chunk], generator)
                 for i in range(0, rays_o.shape[0], chunk)]
        return TeacherRender(*(torch.cat([getattr(p, k) for p in parts]) for k in
                               ("rgb", "depth", "opacity", "s", "sigma_s")))

    def rays_to_file(self, rays_o: Tensor, rays_d: Tensor) -> tuple[Tensor, Tensor]:
        """World rays [R, 3] -> the same rays in the field's file frame (same ray parameter t)."""
        return rays_o @ self._a.T + self._b, rays_d @ self._a.T

    @torch.no_grad()
    def _render_chunk(self, rays_o: Tensor, rays_d: Tensor, generator) -> TeacherRender:
        r, m = rays_o.shape[0], self.n_samples
        s = sample_s(r, m, self.stratified, generator, dtype=rays_o.dtype)
        edges = interval_edges(s)
        t = self.rayspace.t_of_s(rays_o, rays_d, s)                          # [R, M]
        dt = torch.diff(self.rayspace.t_of_s(rays_o, rays_d, edges), dim=-1)  # [R, M]
        o_file, d_file = self.rays_to_file(rays_o, rays_d)
        points = o_file[:, None, :] + t[..., None] * d_file[:, None, :]
        d_unit = d_file / d_file.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sigma, rgb = self.field.query(points.reshape(-1, 3),
                                      d_unit[:, None, :].expand(r, m, 3).reshape(-1, 3))
        sigma = sigma.reshape(r, m).float()
        rgb = rgb.reshape(r, m, 3).float()
        # Optical depth per sample: sigma_file * |d_file| * dt; per unit s divide by ds.
        tau = sigma * d_file.norm(dim=-1, keepdim=True) * dt
        weights = comp.compositing_weights(tau, torch.ones_like(tau))
        colour, depth, opacity = comp.composite(weights, rgb, t, self._background,
                                                  self.rayspace.t_background(rays_o))
        sigma_s = tau / torch.diff(edges, dim=-1)
        return TeacherRender(colour, depth, opacity, s, sigma_s)


# ----------------------------------------------------------------------------------------------
# Loading


def load_teacher(path_or_spec: str | Path, cache: str | Path | None = None,
                 n_samples: int | None = None) -> Teacher:
    """A teacher from a checkpoint file (kind "teacher", model type "grid" or "nerf"), or the
    analytic field of a built-in scene ("builtin:forward" / "builtin:orbit").

    Args:
        path_or_spec: checkpoint path, or "builtin:<rig>".
        cache: folder for generated built-in scenes (default ~/.cache/nerdf).
        n_samples: override the number of render samples (built-in: default 256).
    Raises:
        TeacherError / CheckpointError naming the file and field.
    """
    spec = str(path_or_spec)
    if spec.startswith("builtin:"):
        # One small branch: the built-in scene is generated (cached) and loaded through the same
        # loader as user data, so the analytic field is mapped into that loaded frame.
        from nerdf.train import builtin

        folder = Path(cache) if cache is not None else Path.home() / ".cache" / "nerdf"
        teacher = builtin.load_builtin(spec, folder)[1]
        if n_samples is not None:
            teacher.n_samples = int(n_samples)
        return teacher

    from nerdf.train.checkpoint import CheckpointError, load_checkpoint

    data = load_checkpoint(spec, kind="teacher")
    model = data["model"]
    kind = model.get("type") if isinstance(model, dict) else None
    scene = SceneInfo.from_dict(data["scene"])
    if kind == "grid":
        from nerdf.train.grid_teacher import GridTeacher
        teacher = GridTeacher(model, scene)
    elif kind == "nerf":
        from nerdf.train.nerf_teacher import NerfTeacher
        teacher = NerfTeacher(model, scene)
    else:
        raise CheckpointError(f"{spec}: model.type must be 'grid' or 'nerf', got {kind!r}")
    try:
        teacher.load_state_dict(data["state_dict"])
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0]
        raise CheckpointError(f"{spec}: state_dict does not fit the {kind} model ({first[:200]})"
                              ) from None
    if n_samples is not None:
        teacher.set_render_samples(int(n_samples))
    teacher.eval()
    return teacher
