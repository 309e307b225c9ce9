"""runtime/cameras.py: ray generation, projection, NDC and Camera validation."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.poses import rotation
from nerdf.runtime.cameras import (
    Camera,
    CameraError,
    camera_rays,
    ndc_depth_to_world,
    ndc_rays,
    pixel_grid,
    project,
    rays_for_pixels,
)


def pose(axis=(0.3, -0.5, 0.8), angle=0.7, t=(0.4, -1.2, 3.0)) -> np.ndarray:
    c2w = np.eye(4)
    c2w[:3, :3] = rotation(axis, angle)
    c2w[:3, 3] = t
    return c2w


@pytest.fixture
def cam() -> Camera:
    return Camera(pose(), 420.0, 410.0, 251.3, 190.7, 504, 378, "test")


class TestPixelRays:
    """A pixel's ray: from the camera centre, depth-scaled, back to its pixel, row-major."""

    def test_centre_pixel_ray_is_camera_axis(self):
        c2w = pose()
        cam = Camera(c2w, 300.0, 300.0, 320.0, 240.0, 640, 480)
        o, d = rays_for_pixels(cam, np.array(cam.cx), np.array(cam.cy))
        np.testing.assert_allclose(o, c2w[:3, 3], atol=1e-12)
        np.testing.assert_allclose(d, -c2w[:3, 2], atol=1e-12)

    def test_ray_depth_is_along_camera_axis(self, cam):
        # Directions are scaled so that t is depth: d . (-z axis) == 1 for every pixel.
        _, d = camera_rays(cam)
        np.testing.assert_allclose(d @ (-cam.c2w[:3, 2]), 1.0, atol=1e-5)

    def test_pixel_ray_project_round_trip(self, cam):
        rng = np.random.default_rng(0)
        u = rng.uniform(0, cam.width, 500)
        v = rng.uniform(0, cam.height, 500)
        o, d = rays_for_pixels(cam, u, v)
        t = rng.uniform(0.1, 50.0, 500)[:, None]
        uv = project(cam, o + t * d)
        np.testing.assert_allclose(uv[:, 0], u, atol=1e-6)
        np.testing.assert_allclose(uv[:, 1], v, atol=1e-6)

    def test_camera_rays_order_and_dtype(self, cam):
        o, d = camera_rays(cam)
        assert o.shape == d.shape == (cam.width * cam.height, 3)
        assert o.dtype == d.dtype == np.float32
        u, v = pixel_grid(cam.width, cam.height)
        # Row-major: index = row * width + column; the second ray is column 1 of row 0.
        _, d1 = rays_for_pixels(cam, u.ravel()[1], v.ravel()[1])
        np.testing.assert_allclose(d[1], d1, atol=1e-6)
        assert u[0, 1] == 1.5 and v[1, 0] == 1.5


class TestNdcRays:
    """NDC rays: finite when grazing, start on the near plane, give back world depth."""

    def test_ndc_grazing_rays_stay_finite(self):
        o = np.array([
            [0.1, 0.2, -1.0],     # ordinary
            [0.1, 0.2, -1.0],     # d_z ~ 0 (grazing)
            [0.1, 0.2, -1.0],     # d_z > 0 (pointing backwards)
            [0.3, -0.2, 0.0],     # o_z ~ 0
            [0.3, -0.2, 1e-12],   # o_z just behind the camera plane
            [0.0, 0.0, -1.0],     # d_z exactly 0
        ])
        d = np.array([
            [0.0, 0.0, -1.0],
            [1.0, 0.5, -1e-12],
            [0.2, 0.1, 0.5],
            [0.1, 0.1, 1e-9],
            [0.0, 0.0, -1.0],
            [1.0, 0.0, 0.0],
        ])
        with np.errstate(all="raise"):
            for dtype in (np.float64, np.float32):
                o_ndc, d_ndc = ndc_rays(o.astype(dtype), d.astype(dtype), 504, 378, 420.0, near=1.0)
                assert o_ndc.dtype == dtype
                assert np.all(np.isfinite(o_ndc)) and np.all(np.isfinite(d_ndc))

    @pytest.mark.parametrize("near", [1.0, 0.5, 2.5])
    def test_ndc_near_plane_and_analytic_depth(self, near):
        width, height, focal = 504, 378, 420.0
        rng = np.random.default_rng(1)
        o = np.column_stack([rng.uniform(-0.5, 0.5, 64), rng.uniform(-0.5, 0.5, 64),
                             rng.uniform(-0.3, 0.3, 64)])
        d = np.column_stack([rng.uniform(-0.3, 0.3, 64), rng.uniform(-0.3, 0.3, 64),
                             -np.ones(64)])
        o_ndc, d_ndc = ndc_rays(o, d, width, height, focal, near)
        # s = 0 is the near plane: NDC z = 1 + 2 near / (-near) = -1.
        np.testing.assert_allclose(o_ndc[:, 2], -1.0, atol=1e-12)

        # A world point at depth D on each ray has NDC (a_x x / z, a_y y / z, 1 + 2 near / z), z = -D;
        # it lies on the NDC ray at s = 1 - near / D, and ndc_depth_to_world(s) recovers D.
        depth = rng.uniform(near * 1.01, 200.0, 64)
        t = (depth + o[:, 2]) / -d[:, 2]
        p = o + t[:, None] * d
        z = p[:, 2]
        np.testing.assert_allclose(z, -depth, rtol=1e-12)
        analytic = np.column_stack([-2 * focal / width * p[:, 0] / z, -2 * focal / height * p[:, 1] / z,
                                    1.0 + 2.0 * near / z])
        s = 1.0 - near / depth
        np.testing.assert_allclose(o_ndc + s[:, None] * d_ndc, analytic, atol=1e-9)
        np.testing.assert_allclose(ndc_depth_to_world(s, near), depth, rtol=1e-9)
        assert np.all((s > 0) & (s < 1))


class TestCameraValidation:
    """Camera refuses bad poses and intrinsics naming the field; takes a 3x4 pose."""

    def test_camera_rejects_non_orthonormal(self):
        c2w = pose()
        c2w[:3, :3] *= 1.1
        with pytest.raises(CameraError, match="c2w"):
            Camera(c2w, 100.0, 100.0, 50.0, 50.0, 100, 100)
        mirror = np.diag([1.0, 1.0, -1.0, 1.0])
        with pytest.raises(CameraError, match="c2w"):
            Camera(mirror, 100.0, 100.0, 50.0, 50.0, 100, 100)

    @pytest.mark.parametrize("field,kwargs", [
        ("fx", dict(fx=-1.0)),
        ("fy", dict(fy=0.0)),
        ("fx", dict(fx=float("nan"))),
        ("cx", dict(cx=float("inf"))),
        ("width", dict(width=0)),
        ("height", dict(height=-3)),
        ("width", dict(width=10.5)),
    ])
    def test_camera_validation_names_field(self, field, kwargs):
        args = dict(c2w=np.eye(4), fx=100.0, fy=100.0, cx=50.0, cy=50.0, width=100, height=100)
        args.update(kwargs)
        with pytest.raises(CameraError, match=field):
            Camera(**args)

    def test_camera_rejects_bad_shapes_and_nan(self):
        with pytest.raises(CameraError, match="c2w"):
            Camera(np.eye(3), 1.0, 1.0, 0.0, 0.0, 2, 2)
        bad = np.eye(4)
        bad[0, 3] = np.nan
        with pytest.raises(CameraError, match="c2w"):
            Camera(bad, 1.0, 1.0, 0.0, 0.0, 2, 2)

    def test_camera_accepts_3x4(self):
        cam = Camera(pose()[:3], 100.0, 100.0, 50.0, 50.0, 100, 100)
        assert cam.c2w.shape == (4, 4)
        np.testing.assert_array_equal(cam.c2w[3], [0, 0, 0, 1])


class TestDerivedCameras:
    """Cameras made from a field of view, resized, or written to a dict keep their geometry."""

    def test_from_fov(self):
        cam = Camera.from_fov(np.eye(4), 90.0, 640, 480)
        assert cam.fy == pytest.approx(240.0) and cam.fx == cam.fy
        assert (cam.cx, cam.cy) == (320.0, 240.0)
        # The top edge's centre ray makes half the fov with the axis.
        _, d = rays_for_pixels(cam, np.array(320.0), np.array(0.0))
        assert np.degrees(np.arctan2(d[1], -d[2])) == pytest.approx(45.0)
        for bad in (0.0, 180.0, -5.0, float("nan")):
            with pytest.raises(CameraError, match="fov"):
                Camera.from_fov(np.eye(4), bad, 64, 64)

    def test_resized_keeps_rays(self, cam):
        half = cam.resized(cam.width // 2, cam.height // 2)
        assert (half.width, half.height) == (252, 189)
        assert half.fx == pytest.approx(cam.fx / 2) and half.cy == pytest.approx(cam.cy / 2)
        # The same image point (in relative coordinates) gives the same ray.
        u, v = np.array([10.0, 400.0]), np.array([30.0, 300.0])
        _, d_full = rays_for_pixels(cam, u, v)
        _, d_half = rays_for_pixels(half, u / 2, v / 2)
        np.testing.assert_allclose(d_full, d_half, atol=1e-12)
        assert half.name == cam.name
        np.testing.assert_array_equal(half.c2w, cam.c2w)

    def test_to_dict_fields(self, cam):
        out = cam.to_dict()
        assert set(out) == {"camera_to_world", "fx", "fy", "cx", "cy", "width", "height"}
        np.testing.assert_array_equal(np.array(out["camera_to_world"]), cam.c2w)
