"""Built-in procedural scenes: the analytic field, quadrature, rigs and the dataset writers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nerdf.runtime.cameras import Camera, camera_rays
from nerdf.runtime.capture_files import llff_row, llff_to_opengl

# the built-in scene's three modules: the field, the rigs, the dataset writers
from nerdf.train import scene_field as F
from nerdf.train import scene_rigs as R
from nerdf.train import scenes as S

# Small everything: the whole file runs in seconds.
W, H, VIEWS = 32, 24, 4


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread (as make_scene uses): two are many times slower on a busy machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _points(n: int = 4096, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 3.2 - 1.6).to(dtype)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64).to(dtype)
    return x, d


def _read_png(path, unassociated: bool = True) -> np.ndarray:
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    if unassociated:
        config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, oiio.geterror()
    try:
        return inp.read_image("uint8")
    finally:
        inp.close()


class TestAnalyticField:
    """The analytic field: finite, in range, seeded, follows dtype, bounded in orbit."""

    @pytest.mark.parametrize("kind", R.RIGS)
    def test_field_ranges_finite_deterministic(self, kind):
        x, d = _points()
        field = F.AnalyticField(kind, seed=3)
        sigma, rgb = field.query(x, d)
        assert sigma.shape == (x.shape[0],) and rgb.shape == (x.shape[0], 3)
        assert sigma.dtype == torch.float32 and rgb.dtype == torch.float32
        assert torch.isfinite(sigma).all() and torch.isfinite(rgb).all()
        assert (sigma >= 0).all() and (rgb >= 0).all() and (rgb <= 1).all()
        assert (sigma > 50).any(), "some sampled points should be inside an opaque part"
        sigma2, rgb2 = F.AnalyticField(kind, seed=3).query(x, d)
        assert torch.equal(sigma, sigma2) and torch.equal(rgb, rgb2)
        sigma3, _ = F.AnalyticField(kind, seed=4).query(x, d)
        assert not torch.equal(sigma, sigma3), "the seed should jitter the scene"

    def test_field_follows_dtype_and_direction_length(self):
        x, d = _points(dtype=torch.float64)
        field = F.builtin_teacher("forward")
        sigma64, rgb64 = field.query(x, d)
        assert sigma64.dtype == torch.float64 and rgb64.dtype == torch.float64
        sigma32, rgb32 = field.query(x.float(), d.float())
        assert torch.allclose(sigma32.double(), sigma64, rtol=1e-4, atol=1e-3)
        assert torch.allclose(rgb32.double(), rgb64, atol=1e-4)
        # colour depends on the direction, not on its length
        _, rgb_scaled = field.query(x, 3.7 * d)
        assert torch.allclose(rgb_scaled, rgb64, atol=1e-12)

    def test_orbit_field_is_bounded(self):
        g = torch.Generator().manual_seed(1)
        d = torch.randn(2000, 3, generator=g)
        x = d / d.norm(dim=-1, keepdim=True) * (1.55 + 2.0 * torch.rand(2000, 1, generator=g))
        sigma, _ = F.AnalyticField("orbit").query(x, d)
        assert sigma.max() < 1e-2
        # while the forward field has its floor there
        below = torch.tensor([[0.0, 0.0, -1.05], [2.0, -2.0, -1.1]])
        assert (F.AnalyticField("forward").query(below, torch.ones_like(below))[0] > 50).all()


class TestViewDependence:
    """Colours change with the viewing direction, strongly on the sphere."""

    def test_view_dependence(self):
        field = F.AnalyticField("orbit")
        # a point just inside the sphere's surface facing the light, seen from many directions
        centre = torch.tensor(field.sphere_centre, dtype=torch.float32)
        light = torch.tensor(field.light, dtype=torch.float32)
        x = (centre + light * (field.sphere_radius - 0.005)).expand(64, 3)
        g = torch.Generator().manual_seed(2)
        d = -light + 0.8 * torch.randn(64, 3, generator=g)
        _, rgb = field.query(x.contiguous(), d)
        assert (rgb.max(0).values - rgb.min(0).values).max() > 0.1
        # and the other parts have a (weaker) view-dependent term too
        xb = torch.tensor(field.box_centre, dtype=torch.float32).expand(64, 3).contiguous()
        _, rgb_box = field.query(xb, d)
        assert (rgb_box.max(0).values - rgb_box.min(0).values).max() > 0.02


class TestMasks:
    """Point and region masks mark thin, textured, transparent, opaque parts and edges."""

    def test_masks_of_points(self):
        field = F.AnalyticField("forward")
        pts = torch.tensor(np.stack([field.rod_a * 0.5 + field.rod_b * 0.5, field.box_centre,
                                     field.ell_centre, field.sphere_centre, [0.0, 0.0, 1.4]]),
                           dtype=torch.float32)
        m = field.masks(pts)
        assert m["thin"].tolist() == [True, False, False, False, False]
        assert m["texture"].tolist() == [False, True, False, False, False]
        assert m["transparent"].tolist() == [False, False, True, False, False]
        assert m["opaque"].tolist() == [True, True, False, True, False]

    def test_region_masks_edges(self):
        depth = np.full((12, 14), 4.0)
        depth[2:9, 3:10] = 2.5
        parts = np.zeros((12, 14, len(F.PART_NAMES)))
        parts[0, 0, F.PART_NAMES.index("rod")] = 0.9
        parts[1, 1, F.PART_NAMES.index("box")] = 0.9
        parts[2, 2, F.PART_NAMES.index("ellipsoid")] = 0.3
        m = S.region_masks(parts, depth)
        assert m["thin"].sum() == 1 and m["thin"][0, 0]
        assert m["texture"].sum() == 1 and m["texture"][1, 1]
        assert m["transparent"].sum() == 1 and m["transparent"][2, 2]
        # both sides of each jump, nothing else
        expected = np.zeros((12, 14), bool)
        expected[1:10, 3:10] = True
        expected[2:9, 2:11] = True
        expected[3:8, 4:9] = False
        assert np.array_equal(m["edge"], expected)


def _view_rays(rig: str, width: int = W, height: int = H, index: int = 1):
    cam = (R.forward_rig if rig == "forward" else R.orbit_rig)(3, width, height, 0)[index]
    o, d = camera_rays(cam)
    return torch.from_numpy(o), torch.from_numpy(d)


class TestRenderField:
    """Rendering the field: converged quadrature, background on misses, depth is camera z."""

    @pytest.mark.parametrize("rig", R.RIGS)
    def test_quadrature_converged(self, rig):
        o, d = _view_rays(rig)
        field = F.builtin_teacher(rig)
        near, far = R.rig_bounds(rig)
        a = F.render_field(field, o, d, near, far, 1024)
        b = F.render_field(field, o, d, near, far, 2048)
        assert (a["rgb"] - b["rgb"]).abs().max() < 1.0 / 255.0
        assert (a["opacity"] - b["opacity"]).abs().max() < 1.0 / 255.0
        assert (a["depth"] - b["depth"]).abs().max() < 0.01 * far
        assert (a["rgb"] >= 0).all() and (a["rgb"] <= 1).all()

    def test_render_field_basics(self):
        o, d = _view_rays("orbit")
        field = F.AnalyticField("orbit", background=(0.2, 0.4, 0.6))
        res = field.render(o, d, n_samples=256, parts=True)
        assert res["rgb"].shape == (o.shape[0], 3) and res["depth"].shape == (o.shape[0],)
        # parts add up to the opacity; misses show the background at depth far
        assert torch.allclose(res["parts"].sum(-1), res["opacity"], atol=1e-4)
        miss = res["opacity"] < 1e-4
        assert miss.any() and (res["opacity"] > 0.99).any()
        assert torch.allclose(res["rgb"][miss], torch.tensor([0.2, 0.4, 0.6]), atol=1e-3)
        assert torch.allclose(res["depth"][miss], torch.tensor(field.far), atol=1e-3)
        hit = res["opacity"] > 0.99
        assert ((res["depth"][hit] > field.near) & (res["depth"][hit] < field.far)).all()
        # chunking does not change the answer
        res2 = F.render_field(field, o, d, field.near, field.far, 256, field.background, chunk=37)
        assert torch.allclose(res2["rgb"], res["rgb"], atol=1e-6)
        with pytest.raises(R.SceneError, match="far"):
            F.render_field(field, o, d, 3.0, 2.0)

    def test_depth_is_camera_z(self):
        """Against the flat floor, gt depth is the camera z-distance, not the ray length."""
        field = F.AnalyticField("forward")
        c2w = np.eye(4)
        c2w[2, 3] = 3.0   # camera at z = 3 looking down -z at the floor top z = -1
        cam = Camera(c2w, 20.0, 20.0, 16.0, 12.0, 32, 24)
        o, d = camera_rays(cam)
        corner = torch.tensor([[0, 0], [31, 23]]).T
        idx = corner[1] * 32 + corner[0]
        # pick rays that miss every object: the far corners of the image
        res = F.render_field(field, torch.from_numpy(o)[idx], torch.from_numpy(d)[idx], 2.0, 5.0, 1024)
        assert torch.allclose(res["depth"], torch.tensor([4.0, 4.0]), atol=0.03)


class TestRigs:
    """Camera rigs face the scene, are seeded, and survive LLFF's pose rows."""

    @pytest.mark.parametrize("rig", R.RIGS)
    def test_rigs(self, rig):
        make = R.forward_rig if rig == "forward" else R.orbit_rig
        cams = make(VIEWS, W, H, seed=0)
        assert len(cams) == VIEWS and all(isinstance(c, Camera) for c in cams)
        near, far = R.rig_bounds(rig)
        for cam in cams:
            assert (cam.width, cam.height) == (W, H)
            assert np.isclose(2 * np.degrees(np.arctan(0.5 * W / cam.fx)), R.FOV_X_DEG)
            # the scene centre is in front of the camera, inside [near, far]
            w2c = np.linalg.inv(cam.c2w)
            depth = -(w2c[:3, :3] @ np.zeros(3) + w2c[:3, 3])[2]
            assert near < depth < far
        if rig == "forward":
            axes = np.stack([c.c2w[:3, 2] for c in cams])   # back axes ~ +z
            assert (axes[:, 2] > np.cos(np.radians(15))).all()
        else:
            radii = [np.linalg.norm(c.c2w[:3, 3]) for c in cams]
            assert np.allclose(radii, R.ORBIT_RADIUS)
            assert all(c.c2w[2, 3] > 0 for c in cams)
        again = make(VIEWS, W, H, seed=0)
        assert all(np.array_equal(a.c2w, b.c2w) for a, b in zip(cams, again))
        other = make(VIEWS, W, H, seed=1)
        assert not np.array_equal(cams[0].c2w, other[0].c2w)
        with pytest.raises(R.SceneError, match="n_views"):
            make(0, W, H)

    def test_llff_rows_round_trip(self):
        for cam in R.forward_rig(5, W, H, 2):
            row = llff_row(cam.c2w, (cam.height, cam.width, cam.fx), (1.5, 6.0))
            assert row.shape == (17,)
            mat = row[:15].reshape(3, 5)
            assert np.allclose(mat[:, 0], -cam.c2w[:3, 1])
            assert np.allclose(mat[:, 1], cam.c2w[:3, 0])
            assert np.allclose(mat[:, 2], cam.c2w[:3, 2])
            assert np.allclose(mat[:, 4], [H, W, cam.fx])
            assert np.allclose(llff_to_opengl(row[:15].reshape(1, 3, 5))[0], cam.c2w)
            assert tuple(row[15:]) == (1.5, 6.0)


def _tree(root):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


class TestDatasetWriters:
    """make_scene writes complete, seed-reproducible datasets, leaving torch threads as found."""

    def test_make_scene_forward(self, tmp_path):
        a = tmp_path / "a"
        info = S.make_scene(a, "forward", n_views=VIEWS, width=W, height=H, seed=0, n_samples=512)
        files = _tree(a)
        for i in range(VIEWS):
            for rel in (f"images/{i:03d}.png", f"depth/{i:03d}.npy", f"masks/{i:03d}.npz"):
                assert rel in files
        assert "poses_bounds.npy" in files and "scene.json" in files
        pb = np.load(a / "poses_bounds.npy")
        assert pb.shape == (VIEWS, 17)
        cams = R.forward_rig(VIEWS, W, H, 0)
        for row, cam in zip(pb, cams):
            assert np.allclose(llff_to_opengl(row[:15].reshape(1, 3, 5))[0], cam.c2w)
            assert np.allclose(row[:15].reshape(3, 5)[:, 4], [H, W, cam.fx])
            assert 2.0 <= row[15] < row[16] <= 5.0
        img = _read_png(a / "images/000.png")
        assert img.shape == (H, W, 3)
        depth = np.load(a / "depth/000.npy")
        assert depth.shape == (H, W) and depth.dtype == np.float32
        assert np.allclose(np.percentile(depth, [0.1, 99.9]), pb[0, 15:], rtol=1e-5)
        masks = np.load(a / "masks/000.npz")
        assert set(masks.files) == set(S.MASK_NAMES)
        for name in S.MASK_NAMES:
            assert masks[name].shape == (H, W) and masks[name].dtype == bool
            assert masks[name].any(), name
        meta = json.loads((a / "scene.json").read_text())
        for key in ("generator", "rig", "seed", "n_views", "width", "height", "near", "far",
                    "background", "kind"):
            assert key in meta
        assert meta["generator"] == "nerdf builtin" and meta["rig"] == "forward"
        assert meta["version"] == S.SCENE_VERSION and meta["kind"] == "ndc"
        assert info["rig"] == "forward" and info["seconds"] > 0

        # same seed: identical bytes; another seed: different images
        b = tmp_path / "b"
        S.make_scene(b, "forward", n_views=VIEWS, width=W, height=H, seed=0, n_samples=512)
        for rel in files:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
        c = tmp_path / "c"
        S.make_scene(c, "forward", n_views=VIEWS, width=W, height=H, seed=1, n_samples=512)
        assert (a / "images/000.png").read_bytes() != (c / "images/000.png").read_bytes()
        assert not np.array_equal(np.load(a / "depth/000.npy"), np.load(c / "depth/000.npy"))

    def test_make_scene_orbit(self, tmp_path):
        a = tmp_path / "a"
        n = 6
        S.make_scene(a, "orbit", n_views=n, width=W, height=H, seed=0, n_samples=512,
                     background=(1.0, 1.0, 1.0))
        files = _tree(a)
        tr = json.loads((a / "transforms_train.json").read_text())
        te = json.loads((a / "transforms_test.json").read_text())
        va = json.loads((a / "transforms_val.json").read_text())
        assert len(tr["frames"]) == 4 and len(te["frames"]) == 2 and len(va["frames"]) == 2
        cams = R.orbit_rig(n, W, H, 0)
        assert np.isclose(tr["camera_angle_x"], np.radians(R.FOV_X_DEG))
        for frame, cam in zip(tr["frames"] + te["frames"], cams):
            assert np.allclose(np.array(frame["transform_matrix"]), cam.c2w)
        for split, meta in (("train", tr), ("test", te), ("val", va)):
            for j, frame in enumerate(meta["frames"]):
                assert frame["file_path"] == f"./{split}/r_{j}"
                assert f"{split}/r_{j}.png" in files
        for rel in ("depth/train/r_0.npy", "masks/test/r_1.npz", "scene.json"):
            assert rel in files
        img = _read_png(a / "train/r_0.png")
        assert img.shape == (H, W, 4)
        alpha = img[..., 3]
        assert (alpha == 0).any() and (alpha == 255).any()

        # re-compositing the straight-alpha PNG over the background reproduces the gt render
        field = F.AnalyticField("orbit", 0)
        o, d = camera_rays(cams[0])
        gt = field.render(torch.from_numpy(o), torch.from_numpy(d), n_samples=512)["rgb"].numpy()
        a_ = img[..., 3:].astype(np.float64) / 255.0
        comp = img[..., :3] / 255.0 * a_ + (1.0 - a_)
        assert np.abs(comp.reshape(-1, 3) - gt).max() < 2.5 / 255.0
        depth = np.load(a / "depth/train/r_0.npy")
        assert np.allclose(depth[alpha == 0], field.far, atol=0.02)

        b = tmp_path / "b"
        S.make_scene(b, "orbit", n_views=n, width=W, height=H, seed=0, n_samples=512)
        for rel in files:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
        c = tmp_path / "c"
        S.make_scene(c, "orbit", n_views=n, width=W, height=H, seed=5, n_samples=512)
        assert (a / "train/r_0.png").read_bytes() != (c / "train/r_0.png").read_bytes()

    def test_make_scene_restores_threads(self, tmp_path):
        torch.set_num_threads(2)
        S.make_scene(tmp_path, "orbit", n_views=1, width=4, height=3, n_samples=16)
        assert torch.get_num_threads() == 2


class TestExceptions:
    """Bad rigs, thread counts, kinds and point shapes raise SceneError naming them."""

    def test_bad_arguments(self, tmp_path):
        with pytest.raises(R.SceneError, match="rig"):
            S.make_scene(tmp_path, "spiral")
        with pytest.raises(R.SceneError, match="threads"):
            S.make_scene(tmp_path, "orbit", threads=0)
        with pytest.raises(R.SceneError, match="kind"):
            F.AnalyticField("sideways")
        with pytest.raises(R.SceneError, match=r"\[N, 3\]"):
            F.AnalyticField().query(torch.zeros(4, 2), torch.zeros(4, 2))
