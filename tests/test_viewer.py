"""The viewer page nerdf-serve answers at GET / (runtime/viewer.py, runtime/web/): its files and
headers, /viewer.json, and the page itself in headless Chromium: it draws the frame /render
gives for the same camera, scores poses as pose_stats does, keeps the camera inside the
training poses, shows depth, plays the camera path with reuse."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers.browser import chromium_or_skip, wait_for_frame
from helpers.serve_client import Server
from helpers.tiny_model import export_tiny_model
from nerdf.bench.chromium import canvas_rgb
from nerdf.runtime.images import colorize_depth, read_image, to_uint8
from nerdf.runtime.pose_stats import pose_risk
from nerdf.runtime.viewer import ISOLATION_HEADERS, PAGE_FILES

W, H = 48, 32


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    return export_tiny_model(tmp_path_factory.mktemp("viewer_model") / "scene.onnx", W, H)


@pytest.fixture(scope="module")
def server(model_path):
    srv = Server(model_path, "--quiet", "--queue-timeout", "30")
    yield srv
    assert srv.stop() == 0, srv.lines[-5:]


@pytest.fixture(scope="module")
def browser():
    b = chromium_or_skip()
    yield b
    b.close()


@pytest.fixture(scope="module")
def page(server, browser):
    """The viewer open at W x H on the server, its first frame drawn."""
    wait_for_frame(browser, f"http://127.0.0.1:{server.port}/?w={W}&h={H}")
    return browser


def _decode(data: bytes, tmp_path: Path, name: str) -> np.ndarray:
    path = tmp_path / name
    path.write_bytes(data)
    return read_image(path)


# --------------------------------------------------------------------------- no browser


def test_page_files_are_served_with_isolation_headers(server):
    for path in PAGE_FILES:
        status, headers, body = server.request("GET", path)
        assert status == 200, (path, body[:200])
        for key, value in ISOLATION_HEADERS.items():
            assert headers[key.lower()] == value, (path, key)
        assert body
    status, headers, body = server.request("GET", "/?w=64&h=48")
    assert status == 200 and b'<meta name="nerdf-mode" content="server">' in body
    assert headers["content-type"].startswith("text/html")
    status, _, _ = server.request("GET", "/viewer.js/../etc/passwd")
    assert status == 404
    status, _, _ = server.request("GET", "/info?x=1")
    assert status == 400                    # the other endpoints still take no query


def test_viewer_document(server, model_path):
    status, headers, body = server.request("GET", "/viewer.json")
    assert status == 200 and headers["cross-origin-embedder-policy"] == "require-corp"
    doc = json.loads(body)
    assert doc["camera"]["width"] == W and doc["camera"]["height"] == H
    assert doc["pose_distribution"]["rig"] == "orbit" and "c2ws" not in doc["pose_distribution"]
    assert doc["path"]["shape"] == "orbit" and len(doc["path"]["c2ws"]) >= 60
    assert doc["upsample"] == 1
    # the path nerdf-data make-path --model writes: every pose inside the training region
    dist = json.loads(server.request("GET", "/info")[2])["scene"]["pose_distribution"]
    assert max(pose_risk(dist, np.asarray(c)) for c in doc["path"]["c2ws"]) <= 1.0 + 1e-6


# --------------------------------------------------------------------------- in the browser


def test_viewer_draws_the_frame_render_gives(page, server, tmp_path):
    last = page.execute("return window.nerdfViewer.viewer.last")
    cam = last["camera"]
    assert (cam["width"], cam["height"]) == (W, H)
    shown = canvas_rgb(page)
    assert shown.shape == (H, W, 3)
    assert (np.abs(shown.astype(int) - 255).max(axis=-1) > 8).mean() > 0.05  # not the background
    status, headers, body = server.render(cam)
    assert status == 200, body[:200]
    want = to_uint8(_decode(body, tmp_path, "frame.png")[..., :3])
    assert np.abs(shown.astype(int) - want.astype(int)).max() <= 1
    status_text = page.execute("return document.getElementById('evaluated').textContent")
    assert status_text == "1.00"    # the session's first frame is evaluated whole


def test_pose_risk_in_the_page_is_pose_stats(page, server):
    dist = json.loads(server.request("GET", "/info")[2])["scene"]["pose_distribution"]
    from helpers.tiny_model import orbit_c2ws
    from nerdf.runtime.cameras import look_at

    poses = [*orbit_c2ws(5, radius=3.0, height=2.0),
             look_at(np.array([5.0, 1.0, 0.5]), np.array([0.3, 0.0, 0.0]), np.array([0, 0, 1.0]))]
    got = page.execute("return arguments[0].map(m => window.nerdfViewer.poseRisk(arguments[1], m))",
                       [p.tolist() for p in poses], dist)
    want = [pose_risk(dist, p) for p in poses]
    assert np.allclose(got, want, rtol=1e-9, atol=1e-9), (got, want)


def test_moves_stay_inside_the_training_poses(page, server):
    risk = page.execute("""
        const v = window.nerdfViewer.viewer;
        for (let i = 0; i < 100; i++) v.orbit(3, 25);      // up, towards the pole
        for (let i = 0; i < 100; i++) v.dolly(-400);       // in, far past the orbit radius
        for (let i = 0; i < 100; i++) v.pan(30, -10);
        return window.nerdfViewer.poseRisk(v.dist, v.c2w);""")
    assert risk <= 1.0 + 1e-9
    moved = page.execute("return window.nerdfViewer.viewer.camera()")
    status, headers, _ = server.render(moved)
    assert status == 200 and headers["x-nerdf-pose-risk-level"] == "inside"
    page.execute("window.nerdfViewer.viewer.reset(); return 1")


def test_depth_view_is_colorize_depth(page, server, tmp_path):
    cam = page.execute("return window.nerdfViewer.viewer.last.camera")
    page.execute("return window.nerdfViewer.renderPose(arguments[0], true).then(() => 1)", cam)
    shown = canvas_rgb(page).astype(int)
    status, _, body = server.render(cam, fmt="exr")
    assert status == 200
    exr = _decode(body, tmp_path, "frame.exr")       # R, G, B, A, Z
    want = to_uint8(colorize_depth(exr[..., 4], exr[..., 3])).astype(int)
    assert np.abs(shown - want).max() <= 2 and np.abs(shown - want).mean() < 0.2


def test_camera_path_plays_in_a_session(page):
    page.execute("document.getElementById('play').click(); return 1")
    state = page.wait_for("""
        const v = window.nerdfViewer.viewer;
        return v.pathIndex >= 6 && v.last && [v.pathIndex, Number(v.last.evaluated),
            document.getElementById('status').textContent];""", timeout=30)
    page.execute("window.nerdfViewer.viewer.stopPath(); return 1")
    assert "path frame" in state[2]
    # X-Nerdf-Evaluated-Fraction of the session's reuse (a random-weight model's frames along
    # the orbit may all need evaluating; test_depth_view's same-pose frame reused them all)
    assert 0.0 <= state[1] <= 1.0
    fps = page.execute("return document.getElementById('fps').textContent")
    assert float(fps) > 0
