"""nerdf-serve end to end: a real server process on a free loopback port, a tiny exported model.

The server runs as ``python -m nerdf.runtime.serve`` (as the console script would) with --port 0
and reports its port on stderr; every request goes to 127.0.0.1 only. Load loops are bounded in
count and time.
"""

from __future__ import annotations

import concurrent.futures as cf
import http.client
import importlib.util
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from helpers.serve_client import (
    SERVE_CMD,
    Server,
    big_frame,
    error_message,
    load_serve_load,
    request_cameras,
)
from helpers.tiny_model import export_tiny_model
from nerdf.runtime import serve
from nerdf.runtime.cameras import look_at
from nerdf.runtime.http_server import ConnectionLimits
from nerdf.runtime.images import channel_names, encode_exr, encode_png, read_image
from nerdf.runtime.model import NerdfModel
from nerdf.runtime.pose_stats import risk_level

N_REQUESTS = 200
N_CLIENTS = 8
FAKE_CHECKPOINT = "/home/someone/private/runs/ckpt_final.pt"  # must not reach /info


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    """A tiny NeRDF student exported by the project's own exporter (random weights)."""
    pytest.importorskip("torch")
    path = tmp_path_factory.mktemp("serve_model") / "scene.onnx"
    export_tiny_model(path, extra_meta={"source_checkpoint": FAKE_CHECKPOINT})
    return path


@pytest.fixture(scope="module")
def model(model_path) -> NerdfModel:
    return NerdfModel.open(model_path)


@pytest.fixture(scope="module")
def server(model_path):
    # 8 clients share 2 render slots, so a request may wait for ~3 renders; a generous queue
    # timeout keeps a busy CI machine from turning that wait into 503s (tested separately).
    srv = Server(model_path, "--max-concurrency", "2", "--queue-timeout", "30")
    yield srv
    assert srv.stop() == 0, srv.lines[-5:]


def _decode_png(data: bytes, tmp_path: Path, name: str) -> np.ndarray:
    path = tmp_path / name
    path.write_bytes(data)
    return read_image(path)


# --------------------------------------------------------------------------- endpoints


def _parse(model, body: dict):
    from nerdf.runtime.poses import parse_camera_dict
    return parse_camera_dict(body, model.scene.default_camera, where="request body")


# --------------------------------------------------------------------------- client errors


def _raw(port: int, payload: bytes, timeout: float = 10.0) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        sock.sendall(payload)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


# --------------------------------------------------------------------------- load and failures


# --------------------------------------------------------------------------- startup


def _run_serve(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SERVE_CMD, *args], capture_output=True, text=True, timeout=60)


# --------------------------------------------------------------------------- pure helpers


class _FlatModel:
    """A stand-in model with no default camera and no pose statistics (renders a flat grey)."""

    def __init__(self):
        from nerdf.runtime.contract import SceneInfo
        self.scene = SceneInfo(kind="bounded", near=1.0, far=2.0, background=[0.0, 0.0, 0.0])
        self.metadata = {"head": "rgb", "scene": self.scene, "note": "/tmp/abs/x.pt"}
        self.default_camera = None
        self.providers = ["CPUExecutionProvider"]

    def render_camera(self, cam):
        h, w = cam.height, cam.width
        return {"rgb": np.full((h, w, 3), 0.5, np.float32), "depth": np.ones((h, w), np.float32),
                "opacity": np.ones((h, w), np.float32)}


# --------------------------------------------------------------------------- the tests, a class per behaviour


class TestEndpoints:
    """GET /healthz, GET /info, POST /render: what a client gets."""

    def test_healthz(self, server):
        status, headers, body = server.request("GET", "/healthz")
        assert status == 200
        assert headers["content-type"] == "application/json"
        health = json.loads(body)
        assert health["status"] == "ok"
        # what the model's probe at open found (issue 16: /healthz reports it)
        assert health["model_probe"]["ok"] is True and health["model_probe"]["problem"] is None
        status, headers, body = server.request("HEAD", "/healthz")
        assert status == 200 and body == b"" and int(headers["content-length"]) > 0

    def test_info_is_metadata_without_paths(self, server, model):
        status, headers, body = server.request("GET", "/info")
        assert status == 200 and headers["content-type"] == "application/json"
        info = json.loads(body)
        assert info["head"] == model.head == "fourier"
        assert info["scene"]["default_camera"]["width"] == 48
        assert info["scene"]["pose_distribution"]["rig"] == "orbit"
        assert info["server"]["providers"] == ["CPUExecutionProvider"]
        assert info["server"]["model_file"] == "scene.onnx"
        assert info["server"]["limits"]["max_concurrency"] == 2
        # The absolute path stored in the metadata is reduced to its file name.
        assert info["source_checkpoint"] == "ckpt_final.pt"
        strings = []

        def walk(x):
            if isinstance(x, dict):
                for v in x.values():
                    walk(v)
            elif isinstance(x, list):
                for v in x:
                    walk(v)
            elif isinstance(x, str):
                strings.append(x)
        walk(info)
        assert not [s for s in strings if serve._is_abs_path(s)]
        assert str(server.port) not in json.dumps(info["server"])

    def test_concurrent_renders_match_the_runtime(self, server, model, tmp_path):
        """200 renders, 8 at a time: no 5xx, each PNG identical to the runtime's own encoding."""
        bodies = request_cameras()
        expected = []
        for body in bodies:
            cam = _parse(model, body)
            expected.append(encode_png(model.render_camera(cam)["rgb"]))

        def one(k: int):
            t0 = time.perf_counter()
            status, headers, data = server.render(bodies[k % len(bodies)])
            return k, status, headers, data, time.perf_counter() - t0

        t0 = time.perf_counter()
        with cf.ThreadPoolExecutor(N_CLIENTS) as pool:
            results = list(pool.map(one, range(N_REQUESTS)))
        wall = time.perf_counter() - t0

        statuses = [r[1] for r in results]
        assert statuses.count(200) == N_REQUESTS, sorted(set(statuses))
        for k, _, headers, data, _ in results:
            assert headers["content-type"] == "image/png"
            assert data == expected[k % len(bodies)], f"request {k}: PNG differs from encode_png"
            assert float(headers["x-nerdf-render-ms"]) > 0
            assert 0.0 <= float(headers["x-nerdf-pose-risk"]) <= 1.0 + 1e-6  # training poses
        lat = np.array([r[4] for r in results]) * 1000.0
        figures = {"requests": N_REQUESTS, "clients": N_CLIENTS, "rps": N_REQUESTS / wall,
                   "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                   "render_ms_mean": float(np.mean([float(r[2]["x-nerdf-render-ms"])
                                                    for r in results])),
                   "server_peak_rss_mib": server.peak_rss_mb()}
        print(f"\nnerdf-serve load: {json.dumps(figures)}")
        # Decoded, too: the pixels are what the runtime rendered.
        got = _decode_png(results[0][3], tmp_path, "served.png")
        want = model.render_camera(_parse(model, bodies[0]))["rgb"]
        assert got.shape == want.shape
        assert np.array_equal(np.round(got * 255), np.floor(np.clip(want, 0, 1) * 255 + 0.5))

    @pytest.mark.skipif(importlib.util.find_spec("nerdf.runtime.cli_render") is None,
                        reason="nerdf.runtime.cli_render not present")
    def test_render_matches_cli_render(self, server, model_path, tmp_path):
        """The server's PNG decodes to the pixels `nerdf-render` writes for the same camera."""
        cam = request_cameras()[1]
        pose = tmp_path / "cam.json"
        pose.write_text(json.dumps(cam))
        out = tmp_path / "frames"
        run = subprocess.run([sys.executable, "-m", "nerdf.runtime.cli_render", str(pose), "-m",
                              str(model_path), "-o", str(out), "--quiet"],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        cli = read_image(out / "frame_00000.png")
        status, _, data = server.render(cam)
        assert status == 200
        assert np.array_equal(_decode_png(data, tmp_path, "served.png"), cli)
        assert data == (out / "frame_00000.png").read_bytes()

    def test_exr(self, server, model, tmp_path):
        body = request_cameras()[0]
        status, headers, data = server.render(body, "exr")
        assert status == 200 and headers["content-type"] == "image/x-exr"
        assert data[:4] == b"\x76\x2f\x31\x01"  # OpenEXR magic
        out = model.render_camera(_parse(model, body))
        # Not byte-compared: OpenImageIO stamps EXR headers with the time (capDate). Decoded
        # channels must be exactly what encode_exr stores for the runtime's own render.
        path = tmp_path / "served.exr"
        path.write_bytes(data)
        ref = tmp_path / "ref.exr"
        ref.write_bytes(encode_exr(out["rgb"], depth=out["depth"], opacity=out["opacity"]))
        assert channel_names(path) == channel_names(ref) == ["R", "G", "B", "A", "Z"]
        img = read_image(path)
        assert np.array_equal(img, read_image(ref))
        assert np.array_equal(img[..., :3], out["rgb"])
        assert np.array_equal(img[..., 3], out["opacity"]) and np.array_equal(img[..., 4], out["depth"])

    def test_a_frame_rendered_in_bands_is_the_whole_frame(self, server, model, tmp_path):
        """A frame over serve.BAND_PIXELS renders in bands (its slot may pass to another
        address between two); the served pixels are exactly one whole-frame render's."""
        body = {**request_cameras()[0], "width": 210, "height": 170, "fov_y": 45.0}
        service = serve.RenderService(model, serve.Limits())
        job = service.prepare(json.dumps(body).encode(), "format=exr")
        assert len(service.bands(job)) == -(-170 // (serve.BAND_PIXELS // 210)) > 1
        status, _, data = server.render(body, "exr")
        assert status == 200
        path = tmp_path / "banded.exr"
        path.write_bytes(data)
        whole = model.render_camera(_parse(model, body))
        img = read_image(path)
        assert np.array_equal(img[..., :3], whole["rgb"])
        assert np.array_equal(img[..., 3], whole["opacity"])
        assert np.array_equal(img[..., 4], whole["depth"])

    def test_pose_risk_header_grows_off_the_training_poses(self, server):
        far = look_at(np.array([0.0, 0.0, 12.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
        status, headers, _ = server.render({"camera_to_world": far.tolist()})
        assert status == 200
        risk = float(headers["x-nerdf-pose-risk"])
        assert risk > 1.0
        assert headers["x-nerdf-pose-risk-level"] == risk_level(risk) != "inside"
        status, headers, _ = server.render({})      # the default camera: a training-like pose
        assert status == 200 and headers["x-nerdf-pose-risk-level"] == "inside"


class TestClientErrors:
    """Bad requests: a 4xx naming the field, the server keeps serving."""

    @pytest.mark.parametrize("method, path, body, status, words", [
        ("POST", "/render", "{", 400, ["not valid JSON"]),
        ("POST", "/render", b"\xff\xfe", 400, ["UTF-8"]),
        ("POST", "/render", "[1, 2]", 400, ["JSON object"]),
        ("POST", "/render", '{"fx": NaN}', 400, ["NaN"]),
        ("POST", "/render", '{"fx": -1}', 400, ["fx"]),
        ("POST", "/render", '{"fov": 50}', 400, ["'fov'"]),
        ("POST", "/render", '{"camera_to_world": [1, 2, 3]}', 400, ["camera_to_world"]),
        ("POST", "/render", '{"width": 5000, "height": 100}', 413, ["width", "--max-side"]),
        ("POST", "/render", '{"width": 100, "height": 4097}', 413, ["height", "--max-side"]),
        ("POST", "/render", '{"width": 2000, "height": 1500}', 413, ["pixels", "--max-pixels"]),
        ("POST", "/render", '{"width": 20000}', 400, ["width"]),
        ("POST", "/render", '{"cameras": [{}, {}]}', 400, ["'cameras'"]),  # one frame per request
        ("POST", "/render", '{"path": "/etc/passwd"}', 400, ["'path'"]),  # no paths from requests
        ("POST", "/render?format=jpg", "{}", 400, ["format", "'jpg'"]),
        ("POST", "/render?format=png&format=exr", "{}", 400, ["format"]),
        ("POST", "/render?path=/etc/passwd", "{}", 400, ["'path'"]),
        ("GET", "/render", None, 405, ["GET", "POST"]),
        ("POST", "/healthz", "{}", 405, ["POST"]),
        ("PUT", "/info", "{}", 405, ["PUT"]),
        ("GET", "/render/../etc/passwd", None, 404, ["no such endpoint"]),
        ("GET", "/nope", None, 404, ["/nope"]),
        ("GET", "/info?x=1", None, 400, ["query"]),
    ])
    def test_client_errors(self, server, method, path, body, status, words):
        got, headers, data = server.request(method, path, body)
        assert got == status, data
        assert headers["content-type"] == "application/json"
        message = error_message(data)
        for word in words:
            assert word in message, message
        if status == 405:
            assert headers["allow"]

    def test_body_too_large(self, server):
        big = json.dumps({"name": "x" * 70000})
        status, _, data = server.request("POST", "/render", big)
        assert status == 413
        assert "--max-body" in error_message(data)

    def test_malformed_http(self, server):
        reply = _raw(server.port, b"POST /render HTTP/1.1\r\nHost: x\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 411") and b"Content-Length" in reply
        reply = _raw(server.port, b"POST /render HTTP/1.1\r\nContent-Length: -5\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 400")
        reply = _raw(server.port, b"GET /healthz HTTP/7.0\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 505") and b'{"error":' in reply
        for line in (b"GARBAGE", b"GET /healthz", b"FROB /info HTTP/1.1"):
            reply = _raw(server.port, line + b"\r\n\r\n")
            assert reply.split(b" ")[1] in (b"400", b"501", b"505"), reply
            assert reply.startswith(b"HTTP/1.1 ") and b'{"error":' in reply
        # still serving
        assert server.request("GET", "/healthz")[0] == 200


class TestLoadAndFailures:
    """Concurrency, slow and broken clients, renders that fail: no 5xx, no hang."""

    def test_overload_answers_503_with_retry_after(self, model_path):
        """One render slot, slow frames, several clients: the extra ones get 503 quickly."""
        srv = Server(model_path, "--max-concurrency", "1", "--queue-timeout", "0.05", "--quiet")
        try:
            body = big_frame(200)  # 40k rays: ~0.3 s here, far longer than the queue wait
            t0 = time.perf_counter()
            assert srv.render(body)[0] == 200
            single = time.perf_counter() - t0

            def one(_):
                t = time.perf_counter()
                status, headers, data = srv.render(body)
                return status, headers, data, time.perf_counter() - t

            with cf.ThreadPoolExecutor(5) as pool:
                results = list(pool.map(one, range(5)))
            statuses = [r[0] for r in results]
            assert set(statuses) <= {200, 503}, statuses
            assert 200 in statuses and 503 in statuses, (statuses, single)
            for status, headers, data, seconds in results:
                if status == 503:
                    assert headers["retry-after"] == "1"
                    assert "busy" in error_message(data)
                    assert seconds < single + 2.0  # refused, not queued behind every render
            assert srv.request("GET", "/healthz")[0] == 200
            assert srv.render(request_cameras()[0])[0] == 200
            print(f"\nnerdf-serve overload: statuses {statuses}, single render {single:.2f} s, "
                  f"server peak RSS {srv.peak_rss_mb():.0f} MiB")
        finally:
            assert srv.stop() == 0

    @pytest.mark.slow
    def test_thousand_requests_at_8_concurrent_no_5xx_bounded_memory(self, model_path):
        """Issue 7 load: 1,000 requests (one in ten malformed) from 8 clients over loopback.

        Every request gets exactly its expected status (200, or the 4xx of a malformed one): no 5xx,
        no 503 from the render-slot cap (8 clients on 2 slots wait behind at most 3 renders, well
        inside the 10 s queue timeout), no failed connection. Memory stays bounded: the resident set
        after the load is within 64 MiB of the one after warm-up, and the peak is under 1 GiB.
        """
        load = load_serve_load()
        figures, plan, results = load.load_figures(model_path, n_requests=1000, concurrency=8)
        print(f"\nnerdf-serve issue-7 load: {json.dumps(figures)}")
        assert len(results) == len(plan) == 1000
        assert figures["n_5xx"] == 0 and figures["n_failed"] == 0, figures
        wrong = [(k, r.path, r.expect, res[0]) for k, (r, res) in enumerate(zip(plan, results))
                 if res[0] != r.expect]
        assert not wrong, wrong[:10]
        assert figures["statuses"]["200"] == 900 and "503" not in figures["statuses"]
        assert figures["server_alive_after_load"] and figures["server_exit_code"] == 0
        assert figures["server_rss_end_mib"] - figures["server_rss_after_warmup_mib"] < 64, figures
        assert figures["server_peak_rss_mib"] < 1024, figures
        assert figures["p99_ms"] < 10_000, figures  # inside the queue timeout, with room

    def test_client_disconnect_mid_response(self, model_path):
        """Clients that hang up during a large response do not take the server down."""
        srv = Server(model_path, "--max-concurrency", "2")
        try:
            body = json.dumps(big_frame(300)).encode()  # an EXR of ~1.5 MB
            request = (b"POST /render?format=exr HTTP/1.1\r\nHost: x\r\nContent-Type: "
                       b"application/json\r\nContent-Length: " + str(len(body)).encode() +
                       b"\r\n\r\n" + body)
            for _ in range(2):
                with socket.socket() as sock:
                    # a small receive window (set before connecting) keeps most of the body unsent
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                    sock.settimeout(60)
                    sock.connect(("127.0.0.1", srv.port))
                    sock.sendall(request)
                    assert sock.recv(64).startswith(b"HTTP/1.1 200")
                    # close with unread data: the kernel answers the rest of the body with a reset
            # and one that leaves before the render is done
            with socket.create_connection(("127.0.0.1", srv.port), timeout=60) as sock:
                sock.sendall(request)
            assert srv.wait_for_line("client disconnected", timeout=30), srv.lines[-5:]
            assert srv.request("GET", "/healthz")[0] == 200
            status, _, data = srv.render(request_cameras()[0])
            assert status == 200 and data[:4] == b"\x89PNG"
            assert srv.proc.poll() is None
            assert not any("Traceback" in line for line in srv.lines), srv.lines
        finally:
            assert srv.stop() == 0

    def test_sigterm_finishes_the_request_in_progress(self, model_path):
        srv = Server(model_path, "--quiet")
        result = {}

        def slow():
            result["r"] = srv.render(big_frame(300))  # ~1 s here

        thread = threading.Thread(target=slow)
        thread.start()
        time.sleep(0.1)
        # Connections are accepted in order: once this one is answered, the slow one was accepted.
        assert srv.request("GET", "/healthz")[0] == 200
        srv.proc.send_signal(signal.SIGTERM)
        thread.join(60)
        assert srv.proc.wait(30) == 0
        assert result["r"][0] == 200 and result["r"][2][:4] == b"\x89PNG"
        assert any("stopped" in line for line in srv.lines)
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", srv.port), timeout=2).close()

    def test_sigterm_does_not_wait_for_idle_connections(self, model_path):
        srv = Server(model_path, "--quiet")
        with socket.create_connection(("127.0.0.1", srv.port), timeout=30) as idle:
            assert srv.request("GET", "/healthz")[0] == 200  # the idle one is surely accepted now
            t0 = time.perf_counter()
            assert srv.stop() == 0
            assert time.perf_counter() - t0 < ConnectionLimits.header_timeout / 2
            assert idle.recv(10) == b""

    def test_connection_cap_per_address(self, server):
        """Past max_per_address open connections from one address the server answers 503 at once
        to that address, keeps serving the others, then recovers."""
        import selectors

        extra = 8
        held = [socket.create_connection(("127.0.0.1", server.port), timeout=10)
                for _ in range(ConnectionLimits.max_per_address + extra)]
        try:
            # Refused connections get a canned 503 right away; accepted idle ones hear nothing.
            answered: set[socket.socket] = set()
            with selectors.DefaultSelector() as sel:
                for sock in held:
                    sel.register(sock, selectors.EVENT_READ)
                end = time.monotonic() + 5.0
                while len(answered) < extra and time.monotonic() < end:
                    for key, _ in sel.select(0.2):
                        answered.add(key.fileobj)
                        sel.unregister(key.fileobj)
            assert len(answered) == extra
            for sock in answered:
                reply = sock.recv(4096)
                assert reply.startswith(b"HTTP/1.1 503") and b"Retry-After: 1" in reply, reply
                assert b"127.0.0.1" in reply
            # another client address is not touched by this one's flood
            with socket.socket() as other:
                other.bind(("127.0.0.2", 0))
                other.settimeout(10)
                other.connect(("127.0.0.1", server.port))
                other.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
                assert other.recv(4096).startswith(b"HTTP/1.1 200")
        finally:
            for sock in held:
                sock.close()
        end = time.monotonic() + 10
        while server.request("GET", "/healthz")[0] != 200 and time.monotonic() < end:
            time.sleep(0.05)
        assert server.request("GET", "/healthz")[0] == 200


class TestStartup:
    """Starting the server: bad models and options exit 2 with one line."""

    def test_startup_errors_exit_2_with_one_line(self, tmp_path, model_path):
        missing = _run_serve(str(tmp_path / "nope.onnx"), "--port", "0")
        assert missing.returncode == 2
        assert missing.stderr.count("\n") == 1 and "nope.onnx" in missing.stderr
        assert missing.stderr.startswith("nerdf-serve: error:")

        junk = tmp_path / "junk.onnx"
        junk.write_bytes(b"not an onnx file at all")
        bad = _run_serve(str(junk), "--port", "0")
        assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "junk.onnx" in bad.stderr

        with socket.socket() as taken:
            taken.bind(("127.0.0.1", 0))
            taken.listen(1)
            port = taken.getsockname()[1]
            busy = _run_serve(str(model_path), "--port", str(port))
        assert busy.returncode == 2 and "cannot listen" in busy.stderr, busy.stderr

        assert _run_serve(str(model_path), "--max-concurrency", "0").returncode == 2

    def test_main_returns_exit_codes(self, tmp_path):
        assert serve.main(["--help"]) == 0
        assert serve.main([str(tmp_path / "m.onnx"), "--port", "70000"]) == 2
        assert serve.main([str(tmp_path / "missing.onnx"), "--port", "0", "--quiet"]) == 2

    def test_defaults_bind_loopback(self):
        args = serve.build_parser().parse_args(["scene.onnx"])
        assert args.host == "127.0.0.1"
        assert (args.max_concurrency, args.max_body, args.max_pixels, args.max_side,
                args.queue_timeout) == (2, 65536, 2_000_000, 4096, 0.5)


class TestHelpers:
    """The server's small pure functions."""

    def test_public_json_strips_paths_and_nan(self):
        doc = serve.public_json({"a": "/abs/dir/file.pt", "b": "C:\\runs\\x.pt", "c": "relative/p",
                                 "d": float("nan"), "e": np.float32(1.5), "f": np.arange(2),
                                 "g": "file:///x/y.onnx"})
        assert doc == {"a": "file.pt", "b": "x.pt", "c": "relative/p", "d": None, "e": 1.5,
                       "f": [0, 1], "g": "y.onnx"}

    def test_parse_query(self):
        assert serve.parse_query("") == "png"
        assert serve.parse_query("format=EXR") == "exr"
        for bad in ("format=gif", "fmt=png", "format=png&format=png", "=&&"):
            with pytest.raises(serve.HTTPError) as err:
                serve.parse_query(bad)
            assert err.value.status == 400

    def test_in_process_server_without_default_camera(self):
        srv = serve.make_server(_FlatModel(), "127.0.0.1", 0, serve.Limits(max_concurrency=1),
                                quiet=True)
        thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05})
        thread.start()
        port = srv.server_address[1]
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            conn.request("POST", "/render", body=json.dumps({"width": 8, "height": 4}))
            resp = conn.getresponse()
            assert resp.status == 400 and "no default camera" in error_message(resp.read())
            conn.close()
            cam = {"camera_to_world": np.eye(4).tolist(), "fov_y": 60.0, "width": 8, "height": 4}
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            conn.request("POST", "/render", body=json.dumps(cam))
            resp = conn.getresponse()
            data = resp.read()
            assert resp.status == 200 and data[:4] == b"\x89PNG"
            assert resp.getheader("X-Nerdf-Pose-Risk") is None
            assert resp.getheader("Server") == "nerdf-serve"
            conn.close()
            info = json.loads(srv.service.info_body)
            assert info["note"] == "x.pt" and info["scene"]["default_camera"] is None
            assert srv.service.stats["renders"] == 1
        finally:
            srv.shutdown()
            srv.server_close()
            thread.join(10)
