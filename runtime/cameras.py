"""Pinhole cameras, look-at poses, ray generation and NDC conversion in numpy (torch-free).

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

# Rays whose NDC denominator (the z of the direction scaled to max |d_i| = 1) comes closer to zero
# than this are clamped so that forward-facing conversion stays finite for grazing and backwards
# rays.
NDC_EPS = 1e-6
# Numerical safety (shared with train.rayspace, which puts the same clamps into the ONNX graph):
# - directions with max |d_i| below MIN_DIRECTION count as zero-length (they are never divided by
#   anything smaller);
# - model-space (NDC / bounded) coordinates are clamped to +-MODEL_LIMIT. Rays that see the scene
#   have O(1) model-space coordinates; only rays grazing the near plane or starting absurdly far
#   away get near the bound, and it keeps |d_s|^2 (the interval length) and the student's inputs
#   finite in float32;
# - world ray parameters t (the near-plane shift, rendered depths) are clamped to +-DEPTH_LIMIT.
MIN_DIRECTION = 1e-30
MODEL_LIMIT = 1e6
DEPTH_LIMIT = 1e30
# Rays are float32 in the graph: a camera whose rays would not fit is refused (CameraError).
FLOAT32_MAX = float(np.finfo(np.float32).max)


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
        # The graph takes float32 rays: refuse poses whose rays would overflow there (they become
        # Inf, hence NaN) instead of rendering garbage. max_i |d_i| <= |(x, y, -1)| <= sqrt(3) x the
        # largest of |x|, |y|, 1 over the image corners.
        cx, cy, fx, fy = (float(getattr(self, k)) for k in ("cx", "cy", "fx", "fy"))
        extent_x = max(abs(cx), abs(int(self.width) - cx)) / fx
        extent_y = max(abs(cy), abs(int(self.height) - cy)) / fy
        direction = float(np.sqrt(3.0)) * max(extent_x, extent_y, 1.0)
        origin = float(np.max(np.abs(c2w[:3, 3])))
        if not (direction < FLOAT32_MAX and origin < FLOAT32_MAX):
            raise CameraError(f"{where}rays do not fit float32 (|direction| up to {direction:.3g}, "
                              f"|origin| {origin:.3g}; limit {FLOAT32_MAX:.3g}): intrinsics or "
                              f"translation out of range")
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


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[4, 4] OpenGL camera-to-world at ``eye`` looking at ``target`` (its -z axis), y towards ``up``.

    Raises PoseError when eye == target or ``up`` is parallel to the view: a caller whose up may
    be parallel chooses another up first (train.view_sampling does).
    """
    z = unit_vector(np.asarray(eye, np.float64) - target, "look_at: eye - target")
    x = unit_vector(np.cross(up, z), "look_at: up x view direction (up is parallel to the view)")
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


def unit_vector(v: np.ndarray, what: str) -> np.ndarray:
    """``v / |v|``; PoseError naming ``what`` when v is (nearly) zero."""
    n = float(np.linalg.norm(v))
    if not n > 1e-9:
        # checks imports this module (for Camera), so its PoseError is imported where it is raised.
        from .checks import PoseError

        raise PoseError(f"{what} is degenerate (zero length)")
    return v / n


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
    On that plane o_z = -near exactly, so o'_z = -1 and d'_z = 2: they are written as such, since
    computing o_z + t d_z cancels catastrophically for origins far from the plane.

    Numerical safety (numpy twin of train.rayspace.RaySpace, which the ONNX graph runs):
    - d is first divided by max |d_i| (NDC depends on the direction only), so the grazing clamp
      d_z <= -NDC_EPS acts on the angle to the near plane whatever |d| is;
    - rays with d_z >= -NDC_EPS (grazing or pointing backwards) are clamped there, the near-plane
      shift t to +-DEPTH_LIMIT and the outputs to +-MODEL_LIMIT: such rays see nothing meaningful
      but never produce Inf or NaN. A zero-length d becomes the ray along -z.

    Args:
        rays_o, rays_d: [..., 3] world rays (in the recentred LLFF frame).
    Returns:
        (o', d') each [..., 3], same dtype as the inputs.
    """
    rays_o = np.asarray(rays_o)
    rays_d = np.asarray(rays_d)
    scale = np.maximum(np.abs(rays_d).max(axis=-1, keepdims=True), MIN_DIRECTION)
    d = rays_d / scale
    dz = np.minimum(d[..., 2], -NDC_EPS)
    t = np.clip(-(near + rays_o[..., 2]) / dz, -DEPTH_LIMIT, DEPTH_LIMIT)
    ox, oy = rays_o[..., 0] + t * d[..., 0], rays_o[..., 1] + t * d[..., 1]
    ax, ay = -2.0 * focal / width, -2.0 * focal / height
    ones = np.ones_like(ox)
    o_ndc = np.stack([-ax / near * ox, -ay / near * oy, -ones], -1)
    d_ndc = np.stack([ax * (d[..., 0] / dz + ox / near), ay * (d[..., 1] / dz + oy / near),
                      2.0 * ones], -1)
    o_ndc = np.clip(o_ndc, -MODEL_LIMIT, MODEL_LIMIT)
    d_ndc = np.clip(d_ndc, -MODEL_LIMIT, MODEL_LIMIT)
    return o_ndc.astype(rays_o.dtype), d_ndc.astype(rays_o.dtype)


def ndc_depth_to_world(s: np.ndarray, near: float = 1.0) -> np.ndarray:
    """World depth (along -z of the LLFF frame) of NDC parameter s in [0, 1): near / (1 - s)."""
    return near / np.maximum(1.0 - np.asarray(s), NDC_EPS)
