"""Reuse across the frames of a camera path: exact for a static camera, close to the full render
on a moving one with a fraction of the evaluations, and each fallback triggers when it must."""

from __future__ import annotations

import json

import numpy as np

from nerdf.runtime import cli_render
from nerdf.runtime.cameras import Camera, rays_for_pixels
from nerdf.runtime.metrics import psnr
from nerdf.runtime.reprojection import FrameReuse, ReuseSettings


class PlaneModel:
    """A real-enough model: a textured plane z = -depth (camera looks down -z), rendered exactly,
    that counts the rays it evaluates. Its colour depends on the view direction when
    ``specular`` (a highlight that moves with the eye)."""

    upsample = 1

    def __init__(self, depth: float = 4.0, specular: float = 0.0):
        self.depth, self.specular, self.evaluated = depth, specular, 0

    def _shade(self, o, d):
        t = (o[:, 2] + self.depth) / -d[:, 2]
        x = o + t[:, None] * d
        rgb = np.stack([0.5 + 0.4 * np.sin(3 * x[:, 0]), 0.5 + 0.4 * np.cos(2 * x[:, 1]),
                        0.5 + 0.3 * np.sin(x[:, 0] + x[:, 1])], 1)
        if self.specular:
            unit = d / np.linalg.norm(d, axis=1, keepdims=True)
            rgb = rgb + self.specular * unit[:, :1] ** 2
        return {"rgb": rgb.astype(np.float32), "depth": t.astype(np.float32),
                "opacity": np.ones(len(t), np.float32)}

    def render_rays(self, o, d, chunk=8192):
        self.evaluated += len(o)
        return self._shade(np.asarray(o, np.float64), np.asarray(d, np.float64))

    def render_camera(self, cam, chunk=8192):
        u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        o, d = rays_for_pixels(cam, u.ravel(), v.ravel())
        out = self.render_rays(o, d)
        h, w = cam.height, cam.width
        return {"rgb": out["rgb"].reshape(h, w, 3), "depth": out["depth"].reshape(h, w),
                "opacity": out["opacity"].reshape(h, w)}


def _camera(x: float = 0.0, width: int = 96, height: int = 72) -> Camera:
    c2w = np.eye(4)
    c2w[0, 3] = x
    return Camera(c2w, 80.0, 80.0, width / 2, height / 2, width, height)


class TestStaticCamera:
    """An unchanged camera: the frame is the previous one exactly."""

    def test_static_camera_reuses_every_pixel_exactly(self):
        model = PlaneModel()
        reuse = FrameReuse(model)
        first = reuse.render(_camera())
        second = reuse.render(_camera())
        np.testing.assert_allclose(second["rgb"], first["rgb"], atol=1e-6)
        np.testing.assert_allclose(second["depth"], first["depth"], rtol=1e-6)
        # Only the pixels whose colour reached max_age are evaluated again.
        assert reuse.stats.per_frame[1] <= 1.0 / reuse.settings.max_age + 0.01
        assert reuse.stats.full_frames == 1


class TestMovingCamera:
    """A path: close to the full render with far fewer evaluations."""

    def test_sideways_path_is_close_with_fewer_evaluations(self):
        model, reference = PlaneModel(), PlaneModel()
        reuse = FrameReuse(model)
        scores = []
        for k in range(10):
            cam = _camera(0.01 * k)
            scores.append(psnr(reuse.render(cam)["rgb"], reference.render_camera(cam)["rgb"]))
        assert min(scores) > 35.0
        assert reuse.stats.evaluated_fraction < 0.5
        assert model.evaluated < reference.evaluated / 2

    def test_disoccluded_border_is_evaluated(self):
        model = PlaneModel()
        reuse = FrameReuse(model)
        reuse.render(_camera(0.0))
        out = reuse.render(_camera(0.2))   # 4 px of new image on one side
        np.testing.assert_allclose(out["rgb"], PlaneModel().render_camera(_camera(0.2))["rgb"],
                                   atol=0.02)
        assert reuse.last_reasons["outside"] + reuse.last_reasons["not_landed"] > 0


class TestFallbacks:
    """Each bound triggers: a cut, a view turn past the angle bound, changed intrinsics, frames."""

    def test_a_cut_renders_a_full_frame(self):
        reuse = FrameReuse(PlaneModel())
        reuse.render(_camera(0.0))
        reuse.render(_camera(50.0))
        assert reuse.stats.full_frames == 2 and reuse.stats.per_frame[-1] == 1.0

    def test_view_direction_bound_refreshes_highlights(self):
        model = PlaneModel(specular=0.3)
        reuse = FrameReuse(model, ReuseSettings(max_angle_deg=0.01, max_fresh=1.0))
        reuse.render(_camera(0.0))
        out = reuse.render(_camera(0.05))
        assert reuse.last_reasons["view_turned"] > 0
        np.testing.assert_allclose(out["rgb"], PlaneModel(specular=0.3).render_camera(
            _camera(0.05))["rgb"], atol=1e-5)

    def test_new_intrinsics_render_a_full_frame(self):
        reuse = FrameReuse(PlaneModel())
        reuse.render(_camera(width=96, height=72))
        reuse.render(_camera(width=64, height=48))
        assert reuse.stats.full_frames == 2

    def test_frame_models_always_render_whole_frames(self):
        model = PlaneModel()
        model.upsample = 2
        reuse = FrameReuse(model)
        for _ in range(3):
            reuse.render(_camera())
        assert reuse.stats.full_frames == 3


class TestRenderCommand:
    """nerdf-render --reuse on a real exported model and a camera path."""

    def test_reuse_path_is_close_to_the_full_render(self, tmp_path, capsys):
        from helpers.tiny_model import export_tiny_model
        model = export_tiny_model(tmp_path / "m.onnx", width=64, height=48)
        from nerdf.runtime.model import NerdfModel
        base = NerdfModel.open(model).default_camera
        cams = []
        for k in range(4):
            c2w = base.c2w.copy()
            c2w[:3, 3] += np.array([0.002 * k, 0.0, 0.0])
            cams.append({"camera_to_world": c2w.tolist(), "fx": base.fx, "fy": base.fy,
                         "cx": base.cx, "cy": base.cy, "width": 64, "height": 48})
        pose = tmp_path / "path.json"
        pose.write_text(json.dumps({"cameras": cams}))
        for flag, out in (([], "full"), (["--reuse"], "reuse")):
            assert cli_render.main([str(pose), "-m", str(model), "-o", str(tmp_path / out),
                                    "--format", "exr", "--json", "--quiet", *flag]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["reuse"]["frames"] == 4 and summary["reuse"]["evaluated_fraction"] < 1.0
        from nerdf.runtime.images import read_image
        for k in range(4):
            a = read_image(tmp_path / "full" / f"frame_{k:05d}.exr")[..., :3]
            b = read_image(tmp_path / "reuse" / f"frame_{k:05d}.exr")[..., :3]
            assert psnr(b, a) > 30.0

    def test_max_age_without_reuse_exits_2(self, tmp_path, capsys):
        from helpers.tiny_model import export_tiny_model
        model = export_tiny_model(tmp_path / "m.onnx")
        pose = tmp_path / "p.json"
        pose.write_text(json.dumps({"camera_to_world": np.eye(4).tolist()}))
        code = cli_render.main([str(pose), "-m", str(model), "-o", str(tmp_path / "o"),
                                "--reuse-max-age", "3"])
        assert code == 2 and "--reuse" in capsys.readouterr().err


class TestServeSessions:
    """POST /render?session=ID: a client's path reprojected frame to frame on the server."""

    def test_session_frames_reuse_and_match_the_full_render(self, tmp_path):
        import http.client
        import threading

        from helpers.tiny_model import export_tiny_model
        from nerdf.runtime import serve
        from nerdf.runtime.model import NerdfModel

        model = NerdfModel.open(export_tiny_model(tmp_path / "m.onnx", width=64, height=48))
        srv = serve.make_server(model, "127.0.0.1", 0, quiet=True)
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        port = srv.server_address[1]

        def post(path, body):
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            conn.request("POST", path, body=json.dumps(body),
                         headers={"Content-Type": "application/json"})
            resp = conn.getresponse()
            out = (resp.status, dict(resp.getheaders()), resp.read())
            conn.close()
            return out
        try:
            base = model.default_camera
            fractions = []
            for k in range(3):
                c2w = base.c2w.copy()
                c2w[:3, 3] += np.array([0.002 * k, 0.0, 0.0])
                body = {"camera_to_world": c2w.tolist(), "width": 64, "height": 48}
                status, headers, data = post("/render?format=exr&session=walk-1", body)
                assert status == 200
                fractions.append(float(headers["X-Nerdf-Evaluated-Fraction"]))
                status, _, full = post("/render?format=exr", body)
                assert status == 200
                from nerdf.runtime.images import read_image
                (tmp_path / "a.exr").write_bytes(data)
                (tmp_path / "b.exr").write_bytes(full)
                reused = read_image(tmp_path / "a.exr")[..., :3]
                assert psnr(reused, read_image(tmp_path / "b.exr")[..., :3]) > 30.0
            assert fractions[0] == 1.0 and min(fractions[1:]) < 1.0
            status, _, data = post("/render?session=../x", {})
            assert status == 400 and b"session" in data
        finally:
            srv.shutdown()
            srv.server_close()
