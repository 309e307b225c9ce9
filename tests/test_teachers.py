"""Teachers: the analytic teacher against brute-force quadrature, the grid teacher's training,
checkpoint round trip and resume, the NeRF teacher's shapes and its searchsorted-free sampler."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nerdf.runtime.cameras import Camera
from nerdf.runtime.contract import SceneInfo
from nerdf.train import compositing as comp
from nerdf.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from nerdf.train.grid_teacher import GridTeacher
from nerdf.train.nerf_teacher import NerfTeacher, sample_pdf
from nerdf.train.rayspace import RaySpace
from nerdf.train.teacher_training import (
    GRID_TRAIN_DEFAULTS,
    TeacherTrainingError,
    build_model,
    camera_pixel_rays,
    evaluate,
    train_teacher,
)
from nerdf.train.teachers import (
    AnalyticTeacher,
    Teacher,
    TeacherError,
    interval_edges,
    interval_lengths,
    load_teacher,
    sample_s,
)

NDC_SCENE = SceneInfo(kind="ndc", near=1.5, far=20.0, background=[0.2, 0.3, 0.4],
                      ndc={"width": 32, "height": 24, "focal": 30.0, "near": 1.0})
BOUNDED_SCENE = SceneInfo(kind="bounded", near=2.0, far=6.0, background=[1.0, 1.0, 1.0],
                          pos_scale=2.0)


def _similarity(scale: float, angle_deg: float, shift) -> np.ndarray:
    """x_loaded = M x_file: rotation about (1, 2, 3), uniform scale, translation."""
    axis = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
    a = math.radians(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
    m = np.eye(4)
    m[:3, :3] = scale * rot
    m[:3, 3] = shift
    return m


class BlobField:
    """Two Gaussian blobs in the file frame, colour varying with position and direction."""

    def __init__(self, centres, radius: float, peak: float) -> None:
        self.centres = torch.tensor(np.asarray(centres), dtype=torch.float64)
        self.radius, self.peak = radius, peak

    def query(self, x, d):
        x64 = x.double()
        sigma = sum(self.peak * torch.exp(-((x64 - c) ** 2).sum(-1) / (2 * self.radius ** 2))
                    for c in self.centres)
        rgb = torch.sigmoid(torch.stack([x64[:, 0], x64[:, 1] - x64[:, 2], d.double()[:, 2]], -1))
        return sigma.to(x.dtype), rgb.to(x.dtype)


def _brute_force(field, m_world_from_file, rays_o, rays_d, t0, t1, n=40000, background=None):
    """Dense midpoint quadrature in t, in float64, in the file frame."""
    inv = np.linalg.inv(m_world_from_file)
    o = torch.tensor(rays_o @ inv[:3, :3].T + inv[:3, 3], dtype=torch.float64)
    d = torch.tensor(rays_d @ inv[:3, :3].T, dtype=torch.float64)
    dt = (t1 - t0) / n
    t = t0 + (torch.arange(n, dtype=torch.float64) + 0.5) * dt
    out_rgb, out_op = [], []
    for i in range(o.shape[0]):
        pts = o[i] + t[:, None] * d[i]
        sigma, rgb = field.query(pts, (d[i] / d[i].norm()).expand(n, 3))
        tau = sigma * d[i].norm() * dt
        zero = torch.zeros(1, dtype=torch.float64)
        trans = torch.exp(-torch.cat([zero, torch.cumsum(tau, 0)[:-1]]))
        w = trans * (1 - torch.exp(-tau))
        out_rgb.append((w[:, None] * rgb).sum(0) + (1 - w.sum()) * torch.tensor(background))
        out_op.append(w.sum())
    return torch.stack(out_rgb), torch.stack(out_op)


def _camera(z: float = 0.0, x: float = 0.0, w: int = 32, h: int = 24, f: float = 30.0) -> Camera:
    c2w = np.eye(4)
    c2w[:3, 3] = [x, 0.0, z]
    return Camera(c2w, f, f, w / 2, h / 2, w, h)


def _some_rays(n: int = 12, seed: int = 0, z: float = 0.0):
    """Rays from near the origin towards points scattered around (0, 0, -3), d_z = -1 (z-depth t)."""
    rng = np.random.default_rng(seed)
    o = np.concatenate([rng.uniform(-0.1, 0.1, (n, 2)), np.full((n, 1), z)], 1)
    target = np.array([0.0, 0.0, -3.0]) + rng.uniform(-0.35, 0.35, (n, 3)) * [1, 1, 0]
    d = target - o
    return o, d / -d[:, 2:3]


# ----------------------------------------------------------------------------------------------
# AnalyticTeacher


class TestAnalyticTeacher:
    """The analytic teacher matches dense quadrature, agrees with itself, refuses bad input."""

    @pytest.mark.parametrize("scene", [NDC_SCENE, BOUNDED_SCENE], ids=["ndc", "bounded"])
    def test_analytic_teacher_matches_brute_force_quadrature(self, scene):
        m = _similarity(0.7, 25.0, [0.3, -0.2, 0.5])
        # Blobs at world depths ~3 and ~4.5 along -z (inside both scenes' ranges), given in file frame.
        world_centres = np.array([[0.05, 0.0, -3.0], [-0.1, 0.05, -4.5]])
        inv = np.linalg.inv(m)
        file_centres = world_centres @ inv[:3, :3].T + inv[:3, 3]
        field = BlobField(file_centres, radius=0.25 / 0.7, peak=3.0 * 0.7)
        rays_o, rays_d = _some_rays(16)
        ref_rgb, ref_op = _brute_force(field, m, rays_o, rays_d, 1.0, 8.0, background=scene.background)
        errors = []
        for n in (64, 256, 1024):
            teacher = AnalyticTeacher(field, scene, m, n_samples=n)
            out = teacher.render(torch.tensor(rays_o, dtype=torch.float32),
                                 torch.tensor(rays_d, dtype=torch.float32))
            assert out.s.shape == (16, n) and out.sigma_s.shape == (16, n)
            errors.append(max(float((out.rgb.double() - ref_rgb).abs().max()),
                              float((out.opacity.double() - ref_op).abs().max())))
        assert ref_op.max() > 0.9 and ref_op.min() > 0.05  # the rays really pass through the blobs
        assert errors[-1] < 2e-3, errors
        assert errors[-1] < errors[0], errors  # converges with more samples

    def test_analytic_teacher_outputs_are_self_consistent(self):
        """Compositing the returned sigma_s over the returned s reproduces rgb/opacity; depth is t."""
        field = BlobField([[0.0, 0.0, -3.0]], radius=0.3, peak=40.0)
        teacher = AnalyticTeacher(field, NDC_SCENE, np.eye(4), n_samples=128)
        assert isinstance(teacher, Teacher)
        o, d = _some_rays(8)
        o, d = torch.tensor(o, dtype=torch.float32), torch.tensor(d, dtype=torch.float32)
        out = teacher.render(o, d)
        w = comp.compositing_weights(out.sigma_s, interval_lengths(out.s))
        assert torch.allclose(w.sum(-1), out.opacity, atol=1e-5)
        # NDC: sigma_s = sigma_world |d| dt/ds grows like 1/(1-s)^2 at fixed world density.
        t = RaySpace(NDC_SCENE).t_of_s(o, d, out.s)
        depth = (w * t).sum(-1) + (1 - w.sum(-1)) * NDC_SCENE.far  # background at the far bound
        assert torch.allclose(depth, out.depth, rtol=1e-4)
        opaque = out.opacity > 0.9999   # else the background term (1 - opacity) * far matters
        assert opaque.any()
        # The dense blob (centre at world depth 3) is hit on its front; depth is the ray parameter t.
        assert torch.all((out.depth[opaque] > 2.3) & (out.depth[opaque] < 2.8))  # its front

    def test_analytic_teacher_rejects_bad_inputs(self):
        field = BlobField([[0.0, 0.0, -3.0]], 0.3, 1.0)
        with pytest.raises(TeacherError, match="similarity"):
            AnalyticTeacher(field, NDC_SCENE, np.diag([1.0, 2.0, 1.0, 1.0]))
        with pytest.raises(TeacherError, match="n_samples"):
            AnalyticTeacher(field, NDC_SCENE, np.eye(4), n_samples=0)
        with pytest.raises(TeacherError, match=r"\[R, 3\]"):
            AnalyticTeacher(field, NDC_SCENE).render(torch.zeros(4, 3), torch.zeros(5, 3))


class TestIntervalHelpers:
    """Sample positions are ordered and their intervals tile [0, 1]."""

    def test_interval_helpers(self):
        s = sample_s(3, 4, False)
        assert torch.allclose(interval_edges(s)[0], torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]))
        g = torch.Generator().manual_seed(0)
        s = sample_s(5, 7, True, g)
        assert torch.all(torch.diff(s, dim=-1) > 0)
        assert torch.allclose(interval_lengths(s).sum(-1), torch.ones(5))


# ----------------------------------------------------------------------------------------------
# Grid teacher: a tiny synthetic dataset rendered from an analytic field


TINY_GRID = {"res_init": [12, 12, 12], "res_final": [24, 24, 24], "n_density": [4, 4, 4],
             "n_app": [6, 6, 6], "app_dim": 12, "mlp_width": 16, "n_samples": 32,
             "occ_res": [16, 16, 16]}
TINY_OPTS = {"upsample_at": [0.3, 0.6], "occupancy_at": [0.5], "occupancy_min_steps": 20,
             "samples_schedule": [],
             "batch_rays": 256}


def _synthetic_dataset(n_views: int = 6, w: int = 24, h: int = 18) -> SimpleNamespace:
    """Forward-facing views of two blobs, ground truth from the analytic teacher."""
    scene = SceneInfo(kind="ndc", near=1.5, far=20.0, background=[0.0, 0.0, 0.0],
                      ndc={"width": w, "height": h, "focal": 22.0, "near": 1.0})
    field = BlobField([[0.3, 0.1, -2.5], [-0.4, -0.1, -4.0]], radius=0.4, peak=6.0)
    teacher = AnalyticTeacher(field, scene, np.eye(4), n_samples=96)
    cams, images = [], []
    for k in range(n_views):
        cam = _camera(x=0.15 * (k - n_views / 2), w=w, h=h, f=22.0)
        o, d, _ = camera_pixel_rays(cam, 1)
        images.append(teacher.render(torch.from_numpy(o), torch.from_numpy(d)).rgb.numpy()
                      .reshape(h, w, 3))
        cams.append(cam)
    return SimpleNamespace(root=Path("synthetic"), cameras=cams, images=np.stack(images),
                           split={"train": [k for k in range(n_views) if k % 3],
                                  "test": [k for k in range(n_views) if k % 3 == 0]},
                           scene=scene)


@pytest.fixture(scope="module")
def synthetic():
    return _synthetic_dataset()


@pytest.mark.slow  # trains a grid teacher: 4 s
class TestGridTeacherTraining:
    """Training raises the grid teacher's test PSNR; the saved one evaluates the same."""

    def test_grid_teacher_training_improves_psnr(self, synthetic, tmp_path):
        fresh = build_model("grid", TINY_GRID, synthetic.scene, seed=0)
        before = evaluate(fresh, synthetic, synthetic.split["test"])["psnr"]
        out = tmp_path / "grid.pt"
        metrics = train_teacher(synthetic, "grid", out, steps=100, seed=0, config=TINY_GRID,
                                train_options=TINY_OPTS, eval_every=50, log=lambda *_: None)
        assert metrics["steps"] == 100
        assert metrics["psnr_test"] > before + 5.0, (before, metrics["psnr_test"])
        assert metrics["config"]["res"] == [24, 24, 24]  # upsampled twice
        assert (tmp_path / "grid.pt.metrics.json").is_file()
        assert [row[1] for row in metrics["curve"]] == [50, 100]

        # Round trip: the loaded teacher renders exactly what the trained one evaluated.
        teacher = load_teacher(out)
        assert isinstance(teacher, GridTeacher) and isinstance(teacher, Teacher)
        again = evaluate(teacher, synthetic, synthetic.split["test"])
        assert again["psnr"] == pytest.approx(metrics["psnr_test"], abs=1e-9)
        ckpt = load_checkpoint(out, kind="teacher")
        assert ckpt["model"]["type"] == "grid" and ckpt["step"] == 100


class TestGridTeacherRoundTrip:
    """A saved and loaded grid teacher renders bit-identically, skipping empty cells."""

    def test_grid_teacher_save_load_renders_identically(self, tmp_path, synthetic):
        model = GridTeacher(TINY_GRID, synthetic.scene, seed=3)
        model.upsample([20, 18, 16])
        assert model.update_occupancy() == 1.0          # a fresh field is thin fog everywhere
        model.occupancy[:, :, :8] = False               # x < 0 of the grid: skipped
        path = tmp_path / "t.pt"
        save_checkpoint(path, {"kind": "teacher", "model": {**model.config, "type": "grid"},
                               "scene": synthetic.scene.to_dict(), "state_dict": model.state_dict()})
        loaded = load_teacher(path)
        o, d, _ = camera_pixel_rays(synthetic.cameras[0], 1)
        o, d = torch.from_numpy(o), torch.from_numpy(d)
        a, b = model.render(o, d), loaded.render(o, d)
        for key in ("rgb", "depth", "opacity", "s", "sigma_s"):
            assert torch.equal(getattr(a, key), getattr(b, key)), key
        # Render consistency: sigma_s is the queried model-space density times |d_s|.
        o_s, d_s = model.rayspace(o, d)
        pts = (o_s[:, None] + a.s[..., None] * d_s[:, None]).reshape(-1, 3)
        sigma, _ = model.query(pts, d.repeat_interleave(a.s.shape[1], 0))
        occupied = model.occupied(model.normalise(pts)).view_as(a.s)
        expected = sigma.view_as(a.s) * d_s.norm(dim=-1, keepdim=True)
        assert torch.allclose(a.sigma_s[occupied], expected[occupied], rtol=1e-5, atol=1e-6)
        assert (~occupied).any() and torch.all(a.sigma_s[~occupied] == 0)
        assert torch.equal(loaded.occupancy, model.occupancy)


class TestGridRendering:
    """Top-k colour and the distortion loss equal their exact forms."""

    def test_top_k_colour_is_exact_for_compact_weights(self, synthetic):
        """With each ray's density inside <= k samples, top-k colour equals exact compositing."""
        cfg = {**TINY_GRID, "density_shift": 0.0}
        model = GridTeacher({**cfg, "colour_samples": 6}, synthetic.scene, seed=0)
        model.occupancy.zero_()
        model.occupancy[6:8] = True          # density only in a slab 1/8 of the z range thick
        exact = GridTeacher({**cfg, "colour_samples": 0, "app_threshold": 0.0}, synthetic.scene,
                            seed=0)
        exact.load_state_dict(model.state_dict())
        o, d, _ = camera_pixel_rays(synthetic.cameras[0], 3)
        o, d = torch.from_numpy(o), torch.from_numpy(d)
        with torch.no_grad():
            a, b = model(o, d), exact(o, d)
        assert int(((a["weights"] > 0).sum(-1)).max()) <= 6
        assert float(a["opacity"].max()) > 0.5
        assert torch.allclose(a["rgb"], b["rgb"], atol=1e-6)
        assert torch.allclose(a["depth"], b["depth"])

    def test_distortion_loss_matches_pairwise_sum(self):
        from nerdf.train.grid_teacher import distortion_loss

        g = torch.Generator().manual_seed(0)
        s = sample_s(4, 11, True, g, dtype=torch.float64)
        w = torch.rand(4, 11, generator=g, dtype=torch.float64) / 11
        e = interval_edges(s)
        mid, ds = 0.5 * (e[:, 1:] + e[:, :-1]), e[:, 1:] - e[:, :-1]
        pairwise = (w[:, :, None] * w[:, None, :] * (mid[:, :, None] - mid[:, None, :]).abs()).sum((1, 2))
        expected = (pairwise + (w ** 2 * ds).sum(-1) / 3).mean()
        assert float(distortion_loss(w, s)) == pytest.approx(float(expected), rel=1e-12)


@pytest.mark.slow  # kills and resumes teacher training: 4 s
class TestResume:
    """A killed run resumes to the same weights; a new step budget replaces the old."""

    def test_grid_teacher_resume_continues_a_killed_run(self, synthetic, tmp_path):
        straight = tmp_path / "straight.pt"
        train_teacher(synthetic, "grid", straight, steps=40, seed=1, config=TINY_GRID,
                      train_options=TINY_OPTS, eval_every=10, log=lambda *_: None,
                      final_eval_stride=4)

        class Killed(Exception):
            pass

        def kill_at_30(msg):
            if msg.startswith("step     30"):
                raise Killed

        killed = tmp_path / "killed.pt"
        with pytest.raises(Killed):
            train_teacher(synthetic, "grid", killed, steps=40, seed=1, config=TINY_GRID,
                          train_options=TINY_OPTS, eval_every=10, log=kill_at_30,
                          checkpoint_every_s=0.0, final_eval_stride=4)
        assert load_checkpoint(killed)["step"] == 29  # saved after every step until the kill
        resumed = train_teacher(synthetic, "grid", killed, steps=40, seed=1, resume=True,
                                config=TINY_GRID, train_options=TINY_OPTS, eval_every=10,
                                log=lambda *_: None, final_eval_stride=4)
        assert resumed["steps"] == 40
        a = load_checkpoint(straight)["state_dict"]
        b = load_checkpoint(killed)["state_dict"]
        for key in a:
            assert torch.allclose(a[key].float(), b[key].float(), atol=1e-5), key

    def test_resume_with_a_new_budget_replaces_the_checkpoints(self, synthetic, tmp_path):
        path = tmp_path / "t.pt"
        train_teacher(synthetic, "grid", path, steps=10, seed=1, config=TINY_GRID,
                      train_options=TINY_OPTS, eval_every=100, log=lambda *_: None, final_eval_stride=4)
        logs = []
        longer = train_teacher(synthetic, "grid", path, steps=15, seed=1, resume=True,
                               config=TINY_GRID, train_options=TINY_OPTS, eval_every=100,
                               log=logs.append, final_eval_stride=4)
        assert longer["steps"] == 15 and load_checkpoint(path)["step"] == 15
        assert any("replaced by 15 steps" in m for m in logs)
        # Without a budget the checkpoint's own (now 15 steps) is kept: nothing left to do.
        again = train_teacher(synthetic, "grid", path, steps=None, seed=1, resume=True,
                              config=TINY_GRID, train_options=TINY_OPTS, eval_every=100,
                              log=lambda *_: None, final_eval_stride=4)
        assert again["steps"] == 15


class TestTrainingFailures:
    """A non-finite loss keeps the last good checkpoint; bad arguments raise clearly."""

    def test_non_finite_loss_raises_and_keeps_last_good_checkpoint(self, synthetic, tmp_path):
        bad = SimpleNamespace(**vars(synthetic))
        bad.images = synthetic.images.copy()
        bad.images[bad.split["train"][0], 3, 5] = np.nan   # one poisoned train pixel
        out = tmp_path / "nan.pt"
        with pytest.raises(TeacherTrainingError, match="non-finite loss") as err:
            train_teacher(bad, "grid", out, steps=2000, seed=0, config=TINY_GRID,
                          train_options={**TINY_OPTS, "batch_rays": 64}, checkpoint_every_s=0.0,
                          log=lambda *_: None)
        failed_at = int(str(err.value).split("at step ")[1].split(";")[0])
        if failed_at > 0:
            ckpt = load_checkpoint(out, kind="teacher")
            assert ckpt["step"] == failed_at
            assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values()
                       if v.is_floating_point())

    def test_train_teacher_argument_errors(self, synthetic, tmp_path):
        with pytest.raises(TeacherTrainingError, match="steps and/or minutes"):
            train_teacher(synthetic, "grid", tmp_path / "x.pt")
        with pytest.raises(TeacherTrainingError, match="model_type"):
            train_teacher(synthetic, "voxels", tmp_path / "x.pt", steps=1)
        with pytest.raises(CheckpointError, match="not found"):
            load_teacher(tmp_path / "missing.pt")


# ----------------------------------------------------------------------------------------------
# NeRF teacher


TINY_NERF = {"depth": 3, "width": 32, "skip": 2, "pe_xyz": 4, "pe_dir": 2, "n_coarse": 16,
             "n_fine": 24}


class TestNerfTeacherShapes:
    """NeRF teacher outputs: shapes, finite values, coarse-only sampling and FLOPs."""

    def test_nerf_teacher_shapes_finite_and_coarse_only(self):
        o, d = _some_rays(10)
        o, d = torch.tensor(o, dtype=torch.float32), torch.tensor(d, dtype=torch.float32)
        full = NerfTeacher({}, NDC_SCENE)
        rgb, depth, opacity = full(o, d)
        assert rgb.shape == (10, 3) and depth.shape == (10,) and opacity.shape == (10,)
        out = full.render(o, d)
        assert out.s.shape == (10, 192) and out.sigma_s.shape == (10, 192)
        assert torch.all(torch.diff(out.s, dim=-1) >= 0)
        for v in (rgb, depth, opacity, out.sigma_s):
            assert torch.isfinite(v).all()
        coarse = NerfTeacher({"coarse_only": True}, NDC_SCENE)
        assert coarse.render(o, d).s.shape == (10, 64)
        assert coarse.flops_per_ray() * 4 == full.flops_per_ray()  # 64 vs 64 + 192 evaluations
        # Bounded scene, and a training forward with the coarse branch.
        tiny = NerfTeacher(TINY_NERF, BOUNDED_SCENE)
        g = torch.Generator().manual_seed(0)
        train_out = tiny.training_forward(o, d, generator=g)
        assert train_out["rgb_coarse"].shape == (10, 3) and train_out["s"].shape == (10, 40)


class TestNerfTeacherRoundTrip:
    """A trained NeRF teacher reloads to the same PSNR and exports to ONNX faithfully."""

    def test_nerf_teacher_trains_and_round_trips(self, synthetic, tmp_path):
        out = tmp_path / "nerf.pt"
        metrics = train_teacher(synthetic, "nerf", out, steps=30, seed=0, config=TINY_NERF,
                                train_options={"batch_rays": 128, "lr": 5e-3}, eval_every=15,
                                log=lambda *_: None, final_eval_stride=2)
        assert math.isfinite(metrics["psnr_test"])
        teacher = load_teacher(out)
        assert isinstance(teacher, NerfTeacher)
        again = evaluate(teacher, synthetic, synthetic.split["test"], stride=2)
        assert again["psnr"] == pytest.approx(metrics["psnr_test"], abs=1e-9)
        # bf16 autocast of the MLPs trains too (compositing stays float32).
        bf16 = train_teacher(synthetic, "nerf", tmp_path / "bf16.pt", steps=5, seed=0, config=TINY_NERF,
                             train_options={"batch_rays": 64, "autocast_bf16": True},
                             log=lambda *_: None, final_eval_stride=3)
        assert math.isfinite(bf16["psnr_test"])

    def test_nerf_teacher_exports_to_onnx(self, tmp_path):
        ort = pytest.importorskip("onnxruntime")
        pytest.importorskip("onnx")
        model = NerfTeacher(TINY_NERF, NDC_SCENE).eval()
        o, d = _some_rays(6)
        o, d = torch.tensor(o, dtype=torch.float32), torch.tensor(d, dtype=torch.float32)
        path = tmp_path / "nerf.onnx"
        torch.onnx.export(model, (o, d), str(path), input_names=["rays_o", "rays_d"],
                          output_names=["rgb", "depth", "opacity"], dynamo=False,
                          dynamic_axes={"rays_o": {0: "n"}, "rays_d": {0: "n"}}, opset_version=17)
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        o2, d2 = _some_rays(9, seed=1)
        got = sess.run(None, {"rays_o": o2.astype(np.float32), "rays_d": d2.astype(np.float32)})
        with torch.no_grad():
            ref = model(torch.tensor(o2, dtype=torch.float32), torch.tensor(d2, dtype=torch.float32))
        for a, b in zip(got, ref):
            assert np.allclose(a, b.numpy(), atol=1e-4)


def _sample_pdf_searchsorted(edges, weights, u):
    """Reference: the usual searchsorted-based inverse CDF."""
    w = weights + 1e-5
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    u = u.expand(cdf.shape[0], -1).contiguous()
    inds = torch.searchsorted(cdf, u, right=True)
    below = torch.clamp(inds - 1, min=0, max=weights.shape[-1] - 1)
    above = below + 1
    c0, c1 = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    e0, e1 = torch.gather(edges, 1, below), torch.gather(edges, 1, above)
    denom = torch.where(c1 - c0 < 1e-5, torch.ones_like(c1), c1 - c0)
    return e0 + (u - c0) / denom * (e1 - e0)


class TestSamplePdf:
    """The searchsorted-free sampler equals the searchsorted one and follows the mass."""

    def test_sample_pdf_matches_searchsorted(self):
        g = torch.Generator().manual_seed(0)
        r, b, n = 50, 64, 128
        s = sample_s(r, b, True, g, dtype=torch.float64)
        edges = interval_edges(s)
        weights = torch.rand(r, b, generator=g, dtype=torch.float64) ** 4
        weights[:5] = 0.0                       # empty rays: uniform fallback
        weights[5:10, 20:] = 0.0                # zero bins
        weights[10, 7] = 1.0
        weights[10, :7] = 0.0
        weights[10, 8:] = 0.0                   # a single spike
        for u in (torch.rand(r, n, generator=g, dtype=torch.float64),
                  comp.bin_centres(n, dtype=torch.float64)[None]):
            ours = sample_pdf(edges, weights, u)
            ref = _sample_pdf_searchsorted(edges, weights, u)
            assert torch.allclose(ours, ref, atol=1e-12)
            assert torch.all((ours >= 0) & (ours <= 1))
        # Samples concentrate where the mass is.
        spike = sample_pdf(edges[10:11], weights[10:11], comp.bin_centres(n, dtype=torch.float64)[None])
        inside = (spike >= edges[10, 7]) & (spike <= edges[10, 8])
        assert inside.float().mean() > 0.95


class TestTotalVariationGradient:
    """The TV prior's closed-form gradient (VMGrid.add_tv_grad) equals autograd of tv()."""

    def test_matches_autograd(self):
        from nerdf.train.grid_teacher import VMGrid

        grid = VMGrid([9, 7, 5], [3, 2, 4], 1.0, torch.Generator().manual_seed(0))
        (0.37 * grid.tv()).backward()
        expected = [p.grad.clone() for p in grid.planes]
        for p in grid.parameters():
            p.grad = None
        grid.add_tv_grad(0.37)
        for want, p in zip(expected, grid.planes):
            assert torch.allclose(p.grad, want, atol=1e-6, rtol=1e-5)
        # It adds to what backward left (the colour loss's gradient), it does not replace it.
        before = [p.grad.clone() for p in grid.planes]
        grid.add_tv_grad(0.37)
        for b, want, p in zip(before, expected, grid.planes):
            assert torch.allclose(p.grad, b + want, atol=1e-6, rtol=1e-5)


class TestTeacherCommandLine:
    """nerdf-train teacher --tv: the TV prior's weight reaches the run and its metrics."""

    def test_tv_weight_recorded(self, tmp_path, scene_cache):
        import json

        from nerdf.app.cli_train import main as train_main
        out = tmp_path / "t.pt"
        code = train_main(["teacher", "builtin:forward", "-o", str(out), "--steps", "2", "--tv",
                           "0.7", "--quiet", "--cache", str(scene_cache), "--scene-views", "6",
                           "--scene-size", "32x24", "--threads", "1"])
        assert code == 0
        opts = json.loads(out.with_name(out.name + ".metrics.json").read_text())["train_options"]
        assert opts["tv_density"] == 0.7 and opts["tv_app"] == 0.7

    def test_schedule_flags_recorded(self, tmp_path, scene_cache):
        """--distortion and --upsample-at reach train_options and the run's metrics."""
        import json

        from nerdf.app.cli_train import main as train_main
        out = tmp_path / "t.pt"
        code = train_main(["teacher", "builtin:forward", "-o", str(out), "--steps", "2",
                           "--distortion", "0.004", "--upsample-at", "0.02,0.04,0.07,0.1",
                           "--quiet", "--cache", str(scene_cache), "--scene-views", "6",
                           "--scene-size", "32x24", "--threads", "1"])
        assert code == 0
        opts = json.loads(out.with_name(out.name + ".metrics.json").read_text())["train_options"]
        assert opts["distortion"] == 0.004 != GRID_TRAIN_DEFAULTS["distortion"]
        assert opts["upsample_at"] == [0.02, 0.04, 0.07, 0.1]
        # untouched options keep their defaults
        assert opts["tv_density"] == GRID_TRAIN_DEFAULTS["tv_density"]

    def test_final_resolution_flag_recorded(self, tmp_path, scene_cache):
        """--res-final reaches the grid's config; the run upsamples towards it."""
        import json

        from nerdf.app.cli_train import main as train_main
        out = tmp_path / "t.pt"
        code = train_main(["teacher", "builtin:forward", "-o", str(out), "--steps", "2",
                           "--res-final", "160,144,80", "--quiet", "--cache", str(scene_cache),
                           "--scene-views", "6", "--scene-size", "32x24", "--threads", "1"])
        assert code == 0
        config = json.loads(out.with_name(out.name + ".metrics.json").read_text())["config"]
        assert config["res_final"] == [160, 144, 80]
        assert config["res_init"] == [128, 128, 64]          # the forward scene's own start

    @pytest.mark.parametrize("flags,named", [
        (["--res-final", "500,500"], "--res-final"),
        (["--res-final", "a,b,c"], "--res-final"),
        (["--res-final", "64,64,32"], "res_final"),            # below the grid's start
        (["--res-final", "512,512,256", "--model", "nerf"], "--res-final"),
        (["--distortion", "-0.1"], "--distortion"),
        (["--distortion", "0.01", "--model", "nerf"], "--distortion"),
        (["--upsample-at", "0.2,0.1"], "--upsample-at"),
        (["--upsample-at", "0.1,1.5"], "--upsample-at"),
        (["--upsample-at", "a,b"], "--upsample-at"),
        (["--upsample-at", ","], "--upsample-at"),
    ])
    def test_bad_schedule_refused(self, tmp_path, scene_cache, capsys, flags, named):
        from nerdf.app.cli_train import main as train_main
        code = train_main(["teacher", "builtin:forward", "-o", str(tmp_path / "t.pt"), "--steps",
                           "1", "--cache", str(scene_cache), "--scene-views", "6",
                           "--scene-size", "32x24", *flags])
        err = capsys.readouterr().err
        assert code == 2 and named in err and "Traceback" not in err
        assert not (tmp_path / "t.pt").exists()

    @pytest.mark.parametrize("flags", [["--tv", "-1"], ["--tv", "1", "--model", "nerf"]])
    def test_bad_tv_refused(self, tmp_path, scene_cache, capsys, flags):
        from nerdf.app.cli_train import main as train_main
        code = train_main(["teacher", "builtin:forward", "-o", str(tmp_path / "t.pt"), "--steps",
                           "1", "--cache", str(scene_cache), "--scene-views", "6",
                           "--scene-size", "32x24", *flags])
        assert code == 2 and "--tv" in capsys.readouterr().err
        assert not (tmp_path / "t.pt").exists()
