"""Pinhole cameras, ray generation and NDC conversion in numpy (torch-free).

Conventions (shared by train/, export/ and runtime/):

- ``c2w`` is a camera-to-world 4x4 matrix with OpenGL/Blender axes: camera x right, y up, and the
  camera looks down its -z axis.
- Pixel centres sit at +0.5: pixel (i, j) (column i, row j) is the point (i + 0.5, j + 0.5).
- Ray directions are *not* normalised: in camera space a pixel's direction is
  ``((u - cx) / fx, -(v - cy) / fy, -1)``, so the ray parameter ``t`` is depth along the camera
  axis. Everything downstream (NDC, the s-parameterisation) relies on this.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Rays whose NDC denominators (origin z or direction z) come closer to zero than this are clamped
# so that forward-facing conversion stays finite for grazing and backwards rays.
NDC_EPS = 1e-6


class CameraError(ValueError):
    """A camera description is invalid; the message names the field at fault."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        c2w: [4, 4] camera-to-world matrix (OpenGL axes), float64.
        fx, fy: focal lengths in pixels (> 0).
        cx, cy: principal point in pixels.
        width, height: image size in pixels (> 0).
    """

    c2w: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    name: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        c2w = np.asarray(self.c2w, dtype=np.float64)
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
        where = f"camera {self.name!r}: " if self.name else ""
        if c2w.shape != (4, 4):
            raise CameraError(f"{where}c2w must be 4x4 or 3x4, got shape {c2w.shape}")
        if not np.all(np.isfinite(c2w)):
            raise CameraError(f"{where}c2w has non-finite entries")
        rot = c2w[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
            raise CameraError(f"{where}c2w rotation is not orthonormal with det +1")
        for key in ("fx", "fy"):
            value = float(getattr(self, key))
            if not np.isfinite(value) or value <= 0:
                raise CameraError(f"{where}{key} must be a positive finite number, got {value}")
        for key in ("cx", "cy"):
            if not np.isfinite(float(getattr(self, key))):
                raise CameraError(f"{where}{key} must be finite")
        for key in ("width", "height"):
            value = getattr(self, key)
            if int(value) != value or int(value) <= 0:
                raise CameraError(f"{where}{key} must be a positive integer, got {value}")
        object.__setattr__(self, "c2w", c2w)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for key in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, key, float(getattr(self, key)))

    @classmethod
    def from_fov(cls, c2w, fov_y_deg: float, width: int, height: int, name: str = "") -> "Camera":
        """A centred camera with square pixels from a vertical field of view in degrees."""
        if not np.isfinite(fov_y_deg) or not 0 < fov_y_deg < 180:
            raise CameraError(f"camera {name!r}: fov must be in (0, 180) degrees, got {fov_y_deg}")
        focal = 0.5 * height / np.tan(0.5 * np.deg2rad(fov_y_deg))
        return cls(c2w, focal, focal, width / 2.0, height / 2.0, width, height, name)

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera rendered at another resolution (intrinsics scale with the size)."""
        sx, sy = width / self.width, height / self.height
        return Camera(self.c2w, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy,
                      width, height, self.name)

    def to_dict(self) -> dict:
        """Our single-camera JSON schema (see README: "Camera JSON")."""
        return {
            "camera_to_world": self.c2w.tolist(),
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "width": self.width, "height": self.height,
        }


def pixel_directions(cam: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-space directions of image points.

    Args:
        u, v: [...] pixel coordinates (column, row); pixel centres are at +0.5.
    Returns:
        [..., 3] directions (x, y, -1) in camera space, not normalised.
    """
    x = (np.asarray(u, np.float64) - cam.cx) / cam.fx
    y = -(np.asarray(v, np.float64) - cam.cy) / cam.fy
    return np.stack([x, y, -np.ones_like(x)], axis=-1)


def rays_for_pixels(cam: Camera, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-space rays through image points.

    Returns:
        rays_o [..., 3], rays_d [..., 3] (float64); rays_d = R @ dir_cam, not normalised.
    """
    dirs = pixel_directions(cam, u, v) @ cam.c2w[:3, :3].T
    origins = np.broadcast_to(cam.c2w[:3, 3], dirs.shape).copy()
    return origins, dirs


def pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates u, v, each [height, width] (row-major image order)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5, indexing="xy")
    return u, v


def camera_rays(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """All rays of a camera in row-major order: rays_o, rays_d each [H*W, 3] float32."""
    u, v = pixel_grid(cam.width, cam.height)
    o, d = rays_for_pixels(cam, u.ravel(), v.ravel())
    return o.astype(np.float32), d.astype(np.float32)


def project(cam: Camera, points: np.ndarray) -> np.ndarray:
    """World points [..., 3] to pixel coordinates [..., 2] (u, v). Inverse of rays_for_pixels."""
    w2c = np.linalg.inv(cam.c2w)
    pc = np.asarray(points, np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    depth = -pc[..., 2]
    u = cam.fx * pc[..., 0] / depth + cam.cx
    v = -cam.fy * pc[..., 1] / depth + cam.cy
    return np.stack([u, v], axis=-1)


def ndc_rays(rays_o: np.ndarray, rays_d: np.ndarray, width: int, height: int, focal: float,
             near: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Forward-facing rays to normalised device coordinates, as NeRF does for LLFF.

    The origin is first moved onto the plane z = -near; then with a_x = -2 f / W, a_y = -2 f / H:
        o' = (a_x o_x / o_z, a_y o_y / o_z, 1 + 2 near / o_z)
        d' = (a_x (d_x/d_z - o_x/o_z), a_y (d_y/d_z - o_y/o_z), -2 near / o_z)
    A point o' + s d' with s in [0, 1] runs from the near plane (s = 0) to infinity (s = 1).

    Rays with d_z >= -NDC_EPS (grazing or pointing backwards) and origins with o_z >= -NDC_EPS are
    clamped so the result stays finite; such rays see nothing meaningful but never produce NaN.

    Args:
        rays_o, rays_d: [..., 3] world rays (in the recentred LLFF frame).
    Returns:
        (o', d') each [..., 3], same dtype as the inputs.
    """
    rays_o = np.asarray(rays_o)
    rays_d = np.asarray(rays_d)
    dz = np.minimum(rays_d[..., 2], -NDC_EPS)
    t = -(near + rays_o[..., 2]) / dz
    o = rays_o + t[..., None] * np.concatenate([rays_d[..., :2], dz[..., None]], -1)
    oz = np.minimum(o[..., 2], -NDC_EPS)
    ax, ay = -2.0 * focal / width, -2.0 * focal / height
    o_ndc = np.stack([ax * o[..., 0] / oz, ay * o[..., 1] / oz, 1.0 + 2.0 * near / oz], -1)
    d_ndc = np.stack([
        ax * (rays_d[..., 0] / dz - o[..., 0] / oz),
        ay * (rays_d[..., 1] / dz - o[..., 1] / oz),
        -2.0 * near / oz,
    ], -1)
    return o_ndc.astype(rays_o.dtype), d_ndc.astype(rays_o.dtype)


def ndc_depth_to_world(s: np.ndarray, near: float = 1.0) -> np.ndarray:
    """World depth (along -z of the LLFF frame) of NDC parameter s in [0, 1): near / (1 - s)."""
    return near / np.maximum(1.0 - np.asarray(s), NDC_EPS)
