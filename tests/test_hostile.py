"""Hostile networks and broken models (issue 16): idle, slow and abusive clients cannot starve the
server, every kind of error has one status code, and a model that renders NaN never ships a frame.
All traffic is bounded loopback traffic."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from helpers.serve_client import (
    SERVE_CMD,
    Server,
    big_frame,
    error_message,
    load_serve_load,
    request_cameras,
)
from nerdf.runtime import cli_render, serve
from nerdf.runtime.model import ModelError, ModelOutputError, NerdfModel


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    from helpers.tiny_model import export_tiny_model
    return export_tiny_model(tmp_path_factory.mktemp("hostile") / "scene.onnx")


@pytest.fixture(scope="module")
def nan_model(tmp_path_factory, model_path) -> Path:
    """The tiny model with one NaN in its first weight matrix (a model file broken in transit)."""
    model = onnx.load(str(model_path))
    for init in model.graph.initializer:
        array = numpy_helper.to_array(init)
        if array.dtype == np.float32 and array.ndim == 2 and array.size > 100:
            array = array.copy()
            array.flat[0] = np.nan
            init.CopyFrom(numpy_helper.from_array(array, init.name))
            break
    path = tmp_path_factory.mktemp("nan") / "nan.onnx"
    onnx.save(model, str(path))
    return path


@pytest.mark.slow  # flood loads against a server: 4-8 s each
class TestFloodsCannotStarveTheServer:
    """Idle floods, slow senders and an over-cap address while clients render."""

    def test_renders_and_healthz_survive_idle_and_slow_floods(self, model_path):
        load = load_serve_load()
        figures = load.hostile_figures(
            model_path, idle=300, slow=20, renderers=4, renders_each=10, per_address=32,
            min_seconds=4.0, server_args=("--max-concurrency", "2", "--queue-timeout", "10",
                                          "--quiet", "--header-timeout", "1.5"))
        print(f"\nnerdf-serve hostile load: {json.dumps(figures)}")
        assert figures["n_5xx"] == 0 and figures["n_failed"] == 0, figures
        assert figures["statuses"] == {"200": figures["requests"]}
        assert figures["healthz_requests"] > 0 and figures["healthz_failed"] == 0, figures
        assert figures["healthz_p99_ms"] < 1000, figures   # target 100 ms: BENCHMARKS.md
        # the per-address cap refused exactly the excess of the over-cap address
        assert figures["over_cap_refused_503"] == 10, figures
        # slow senders were cut at the header deadline with 408 (and came back)
        assert figures["slow_answers"].get("408", 0) > 0, figures
        assert figures["server_alive"] and figures["server_exit_code"] == 0
        assert figures["server_peak_rss_mib"] < 1024, figures

    def test_slow_sender_gets_408_at_the_header_deadline(self, model_path):
        srv = Server(model_path, "--quiet", "--header-timeout", "1")
        try:
            with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as sock:
                t0 = time.perf_counter()
                sock.sendall(b"GET /healthz HTTP/1.1\r\n")   # and never the rest
                reply = sock.recv(4096)
                waited = time.perf_counter() - t0
            assert reply.startswith(b"HTTP/1.1 408") and b"within 1 s" in reply, reply
            assert 0.8 < waited < 5.0, waited
            assert srv.request("GET", "/healthz")[0] == 200
        finally:
            assert srv.stop() == 0

    def test_render_queue_is_bounded_with_503_and_retry_after(self, model_path):
        srv = Server(model_path, "--quiet", "--max-concurrency", "1", "--max-queue", "0",
                     "--queue-timeout", "30")
        try:
            body = big_frame(1400)   # 1.96M rays: over a second here
            results = []

            def one():
                t = time.perf_counter()
                results.append((*srv.render(body)[:2], time.perf_counter() - t))

            first = threading.Thread(target=one)
            first.start()
            time.sleep(0.3)      # the first render holds the only slot
            t0 = time.perf_counter()
            status, headers, data = srv.render(body)
            refused_after = time.perf_counter() - t0
            first.join(60)
            assert results[0][0] == 200 and results[0][2] > refused_after
            assert status == 503 and headers["retry-after"] == "1" and "busy" in error_message(data)
            # /healthz is answered on the event loop, not behind the render
            assert srv.request("GET", "/healthz")[0] == 200
        finally:
            assert srv.stop() == 0


class TestFairShare:
    """One address's flood of large renders cannot starve another address's small ones, and
    every early refusal is read by the client instead of a reset (issue 23)."""

    def test_small_renders_are_answered_while_another_address_floods(self, model_path):
        load = load_serve_load()
        figures = load.fairness_figures(model_path, large_clients=12, small_requests=10)
        print(f"\nnerdf-serve fair share: {json.dumps(figures)}")
        fair = figures["fair_share"]
        assert fair["answers"]["127.0.0.1 (small)"] == {"200": 10}, fair
        assert fair["small_p50_ms"] < 1000, fair      # the target; ~70 ms here
        assert fair["answers"]["127.0.0.2 (large)"].get("200", 0) > 0, fair   # not starved
        assert set(fair["answers"]["127.0.0.2 (large)"]) <= {"200", "503"}, fair
        assert figures["long_line"] == {"request_line_bytes": 200_000, "status": 414,
                                        "error": None}, figures
        assert figures["server_alive"] and figures["server_exit_code"] == 0

    @staticmethod
    def _send_then_read(port: int, payload: bytes, source: str = "127.0.0.1") -> bytes:
        """Send everything, then read the answer to the end: a reset raises here."""
        with socket.socket() as sock:
            sock.bind((source, 0))
            sock.settimeout(10)
            sock.connect(("127.0.0.1", port))
            sock.sendall(payload)
            chunks = []
            while chunk := sock.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks)

    def test_early_refusals_are_read_not_reset(self, model_path):
        srv = Server(model_path, "--quiet", "--max-per-address", "2")
        try:
            cases = [
                (b"GET /" + b"a" * 200_000 + b" HTTP/1.1\r\n\r\n", b"414", b"request line"),
                (b"GET /healthz HTTP/1.1\r\nX-A: " + b"a" * 200_000 + b"\r\n\r\n", b"431",
                 b"headers"),
                # declared past the body drain limit (4 x --max-body here): answered unread
                (b"POST /render HTTP/1.1\r\nContent-Length: 5000000\r\n\r\n" + b"x" * 500_000,
                 b"413", b"--max-body"),
            ]
            for k, (payload, status, words) in enumerate(cases):
                # each from its own address: a lingering one still counts against the cap of 2
                reply = self._send_then_read(srv.port, payload, f"127.0.0.{11 + k}")
                assert reply.startswith(b"HTTP/1.1 " + status) and words in reply, reply[:300]
            # the per-address cap's canned 503, while the refused client is still sending
            with socket.create_connection(("127.0.0.1", srv.port)) as a, \
                    socket.create_connection(("127.0.0.1", srv.port)) as b:
                reply = self._send_then_read(srv.port, b"POST /render HTTP/1.1\r\n"
                                             b"Content-Length: 300000\r\n\r\n" + b"{" * 300_000)
                assert reply.startswith(b"HTTP/1.1 503") and b"Retry-After: 1" in reply, reply
                del a, b
            assert srv.request("GET", "/healthz")[0] == 200
        finally:
            assert srv.stop() == 0


class TestOneStatusPerError:
    """400 malformed, 413 too large, 415 wrong type, 503 busy, 500 model failure (README table)."""

    @pytest.mark.parametrize("body, headers, status, words", [
        ("{", {"Content-Type": "application/json"}, 400, ["not valid JSON"]),
        ('{"width": 5000}', {}, 413, ["--max-side"]),
        ('{"width": 2000, "height": 1500}', {}, 413, ["--max-pixels"]),
        ('{"name": "' + "x" * 70000 + '"}', {}, 413, ["--max-body"]),
        ("{}", {"Content-Type": "text/plain"}, 415, ["text/plain", "application/json"]),
        ("{}", {"Content-Type": "application/x-www-form-urlencoded"}, 415, ["Content-Type"]),
        ("{}", {"Content-Type": "application/json; charset=utf-8"}, 200, []),
    ])
    def test_status_codes(self, model_path, body, headers, status, words):
        srv = Server(model_path, "--quiet")
        try:
            got, _, data = srv.request("POST", "/render", body, headers=headers)
            assert got == status, data[:200]
            if status != 200:
                for word in words:
                    assert word in error_message(data)
        finally:
            assert srv.stop() == 0

    def test_readme_error_table_matches_the_code(self):
        readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
        table = readme.split("### Status codes", 1)[1].split("\n\n", 2)[1]
        codes = {int(line.split("|")[1].strip()) for line in table.splitlines()
                 if line.startswith("| ") and line.split("|")[1].strip().isdigit()}
        assert {400, 404, 405, 408, 411, 413, 414, 415, 431, 500, 501, 503, 505} == codes


class TestBrokenModels:
    """A model that renders NaN is refused at open; a render that goes bad is a clear failure."""

    def test_nan_weight_is_refused_at_open(self, nan_model):
        with pytest.raises(ModelError, match="refused.*not finite"):
            NerdfModel.open(nan_model)
        model = NerdfModel.open(nan_model, probe=False)     # asked not to probe: opens ...
        with pytest.raises(ModelOutputError, match="not finite"):
            model.render_camera(model.default_camera)    # ... but no render passes the check

    def test_nerdf_render_refuses_it_and_writes_nothing(self, nan_model, tmp_path, capsys):
        pose = tmp_path / "pose.json"
        pose.write_text(json.dumps({"camera_to_world": np.eye(4).tolist()}))
        out = tmp_path / "frames"
        assert cli_render.main([str(pose), "-m", str(nan_model), "-o", str(out)]) == 2
        err = capsys.readouterr().err
        assert "refused" in err and "not finite" in err and "Traceback" not in err
        assert not out.exists()

    def test_nerdf_serve_refuses_it_at_start(self, nan_model):
        proc = subprocess.run([*SERVE_CMD, str(nan_model), "--port", "0"], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2
        assert "refused" in proc.stderr and "not finite" in proc.stderr
        assert "Traceback" not in proc.stderr

    def test_render_that_goes_bad_is_exit_1_and_no_frame(self, model_path, tmp_path, capsys,
                                                         monkeypatch):
        def broken(self, cam, chunk=8192):
            raise ModelOutputError(f"{self.path.name}: the model's rgb is not finite at 3 of 48 "
                                   f"values (NaN or Inf); the model file is broken, nothing was "
                                   f"written")
        pose = tmp_path / "pose.json"
        pose.write_text(json.dumps({"camera_to_world": np.eye(4).tolist()}))
        original = NerdfModel.open

        def open_then_break(*args, **kwargs):
            model = original(*args, **kwargs)
            monkeypatch.setattr(NerdfModel, "render_camera", broken)
            return model
        monkeypatch.setattr(NerdfModel, "open", open_then_break)
        out = tmp_path / "frames"
        assert cli_render.main([str(pose), "-m", str(model_path), "-o", str(out)]) == 1
        err = capsys.readouterr().err
        assert "not finite" in err and "internal error" not in err
        assert not list(out.glob("*.png")) if out.exists() else True

    def test_serve_answers_500_with_the_reason(self, model_path):
        model = NerdfModel.open(model_path)

        class GoesBad:
            scene, metadata, default_camera = model.scene, model.metadata, model.default_camera
            providers, probe_result = model.providers, model.probe_result

            def render_camera(self, cam):
                raise ModelOutputError("scene.onnx: the model's rgb is not finite at 5 of 6 "
                                       "values (NaN or Inf)")

        srv = serve.make_server(GoesBad(), "127.0.0.1", 0, quiet=True)
        thread = threading.Thread(target=srv.serve_forever, daemon=True)
        thread.start()
        try:
            import http.client
            conn = http.client.HTTPConnection("127.0.0.1", srv.server_address[1], timeout=30)
            conn.request("POST", "/render", body=json.dumps(request_cameras()[0]))
            resp = conn.getresponse()
            body = resp.read()
            assert resp.status == 500
            assert "model failure" in error_message(body) and "not finite" in error_message(body)
            conn.close()
            conn = http.client.HTTPConnection("127.0.0.1", srv.server_address[1], timeout=30)
            conn.request("GET", "/healthz")
            assert conn.getresponse().status == 200
        finally:
            srv.shutdown()
            srv.server_close()

    def test_healthz_reports_the_probe(self, model_path):
        srv = Server(model_path, "--quiet")
        try:
            _, _, body = srv.request("GET", "/healthz")
            probe = json.loads(body)["model_probe"]
            assert probe["ok"] is True and probe["pixels"] == 48
        finally:
            assert srv.stop() == 0

    def test_nerdf_export_refuses_non_finite_weights(self, tmp_path, capsys):
        import torch

        from helpers.scene_infos import ndc_scene
        from nerdf.export import cli as export_cli
        from nerdf.train.checkpoint import build_checkpoint, save_checkpoint
        from nerdf.train.student import Student, StudentConfig

        student = Student(StudentConfig(depth=2, width=16, n_fourier=2, n_points=2,
                                        n_samples=8, pe_freqs=2, sh_degrees=2), ndc_scene())
        state = student.state_dict()
        state["mlp.inp.weight"][0, 0] = float("nan")
        ckpt = tmp_path / "nan.pt"
        save_checkpoint(ckpt, build_checkpoint("student", {"type": "student",
                                                           **student.config.to_dict()},
                                               student.scene.to_dict(), state))
        assert export_cli.main([str(ckpt), "--no-bench"]) == 2
        err = capsys.readouterr().err
        assert "mlp.inp.weight" in err and "non-finite" in err
        assert not (tmp_path / "nan.onnx").exists()
        del torch
