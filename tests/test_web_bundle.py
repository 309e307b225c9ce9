"""The static web bundle (export/web_bundle.py, nerdf-export --web): its files, the pinned
onnxruntime-web tarball and its integrity, the folders and models it refuses, the isolation
headers of python -m nerdf.runtime.viewer, and the page rendering the graph in headless
Chromium (onnxruntime-web, WASM) against nerdf-render's PNG of the same pose (>= 40 dB), for a
per-ray NDC model and a frame model."""

from __future__ import annotations

import json
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from helpers.browser import chromium_or_skip, nerdf_render_png, static_server, wait_for_frame
from nerdf.export import web_bundle
from nerdf.runtime.metrics import psnr
from nerdf.runtime.viewer import ISOLATION_HEADERS

POSE_W, POSE_H = 40, 30


@pytest.fixture(scope="module")
def tarball() -> Path:
    """The pinned onnxruntime-web tarball (downloaded once into the cache when missing)."""
    try:
        return web_bundle.ort_web_tarball()
    except web_bundle.BundleError as err:
        pytest.skip(f"onnxruntime-web {web_bundle.ORT_WEB_VERSION} is not available: {err}")


@pytest.fixture(scope="module")
def ndc_model(tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    from helpers.students import export_ndc_model

    return export_ndc_model(tmp_path_factory.mktemp("web_ndc"))


@pytest.fixture(scope="module")
def frame_model(tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    from helpers.students import frame_student
    from nerdf.export.onnx_export import export_student

    path = tmp_path_factory.mktemp("web_frame") / "scene.onnx"
    export_student(frame_student(2), path, bench=False)
    return path


@pytest.fixture(scope="module")
def browser():
    b = chromium_or_skip()
    yield b
    b.close()


def _fixed_pose(model: Path) -> dict:
    """A pose a little off the default camera, at POSE_W x POSE_H (centred, square pixels)."""
    from nerdf.runtime.model import NerdfModel

    cam = NerdfModel.open(model, threads=1).default_camera
    c2w = cam.c2w.copy()
    c2w[:3, 3] += 0.3 * c2w[:3, 0] - 0.1 * c2w[:3, 1]    # right and down, same orientation
    f = cam.fy * POSE_H / cam.height
    return {"camera_to_world": c2w.tolist(), "fx": f, "fy": f, "cx": POSE_W / 2,
            "cy": POSE_H / 2, "width": POSE_W, "height": POSE_H}


def _page_render(browser, url: str, camera: dict) -> np.ndarray:
    from nerdf.bench.chromium import canvas_rgb

    wait_for_frame(browser, url + f"?w={POSE_W}&h={POSE_H}&ep=wasm")
    browser.set_script_timeout(60)
    browser.execute("return window.nerdfViewer.renderPose(arguments[0]).then(() => 1)", camera)
    return canvas_rgb(browser)


# --------------------------------------------------------------------------- no browser


def test_bundle_files(tarball, ndc_model, tmp_path):
    report = web_bundle.write_bundle(ndc_model, tmp_path / "web")
    folder = Path(report["folder"])
    names = {p.name for p in folder.iterdir()}
    assert {"index.html", "viewer.js", "viewer.css", "viewer.json", "scene.onnx", "bundle.json",
            "README.txt", *web_bundle.ORT_WEB_FILES} == names
    assert b'content="client"' in (folder / "index.html").read_bytes()
    assert (folder / "scene.onnx").read_bytes() == ndc_model.read_bytes()
    manifest = json.loads((folder / "bundle.json").read_text())
    assert manifest["onnxruntime_web"]["version"] == web_bundle.ORT_WEB_VERSION == "1.31.1"
    assert json.loads((folder / "viewer.json").read_text())["scene_kind"] == "ndc"
    assert 25 < report["size_mb"] < 40
    # rewriting a bundle in place is fine; a foreign non-empty folder is refused
    web_bundle.write_bundle(ndc_model, folder)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(web_bundle.BundleError, match="not a nerdf web bundle"):
        web_bundle.write_bundle(ndc_model, other)


def test_tarball_integrity_is_checked(tmp_path):
    folder = tmp_path / "onnxruntime-web"
    folder.mkdir()
    bad = folder / f"onnxruntime-web-{web_bundle.ORT_WEB_VERSION}.tgz"
    bad.write_bytes(b"not the tarball")
    with pytest.raises(web_bundle.BundleError, match="not in the cache"):
        web_bundle.ort_web_tarball(tmp_path, download=False)
    with pytest.raises(web_bundle.BundleError, match="integrity"):
        web_bundle.ort_web_files(bad)
    assert web_bundle.integrity_of(b"") == (
        "sha512-z4PhNX7vuL3xVChQ1m2AB9Yg5AULVxXcg/SpIdNs6c5H0NE8XYXysP+DGNKHfuwvY7kxvUdBeoGlODJ6+SfaPg==")


def test_fp16_models_are_refused():
    assert "fp16" in web_bundle.refusal({"precision": "fp16"})
    assert web_bundle.refusal({"precision": "int8"}) is None


def test_static_server_sends_isolation_headers(tarball, ndc_model, tmp_path):
    folder = Path(web_bundle.write_bundle(ndc_model, tmp_path / "web")["folder"])
    with static_server(folder) as url:
        for name, ctype in (("", "text/html"), ("ort-wasm-simd-threaded.jsep.wasm",
                                                "application/wasm"),
                            ("ort.min.mjs", "text/javascript")):
            with urllib.request.urlopen(url + name, timeout=10) as resp:
                assert resp.headers["Content-Type"].startswith(ctype), name
                for key, value in ISOLATION_HEADERS.items():
                    assert resp.headers[key] == value


def test_export_cli_writes_the_bundle(tarball, tmp_path):
    pytest.importorskip("torch")
    from helpers.scene_infos import ndc_scene
    from helpers.students import make_student, write_checkpoint
    from nerdf.export.cli import main

    ckpt = write_checkpoint(tmp_path / "student.pt", make_student(ndc_scene()))
    assert main([str(ckpt), "-o", str(tmp_path / "scene.onnx"), "--no-bench",
                 "--web", str(tmp_path / "web")]) == 0
    assert (tmp_path / "web" / "scene.onnx").read_bytes() == (tmp_path / "scene.onnx").read_bytes()
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("x")
    assert main([str(ckpt), "-o", str(tmp_path / "b.onnx"), "--no-bench",
                 "--web", str(tmp_path / "taken")]) == 2
    assert not (tmp_path / "b.onnx").exists()     # refused before the export


# --------------------------------------------------------------------------- in the browser


@pytest.mark.slow  # headless Chromium renders a page: 10-12 s each
@pytest.mark.parametrize("which", ["ndc_model", "frame_model"])
def test_page_render_matches_nerdf_render(which, request, tarball, browser, tmp_path):
    model = request.getfixturevalue(which)
    folder = Path(web_bundle.write_bundle(model, tmp_path / "web")["folder"])
    camera = _fixed_pose(model)
    with static_server(folder) as url:
        shown = _page_render(browser, url, camera)
        backend = browser.execute("return window.nerdfViewer.backend")
    assert "wasm" in backend and "1.31.1" in backend
    want = nerdf_render_png(model, camera, tmp_path / "native")
    assert shown.shape == want.shape == (POSE_H, POSE_W, 3)
    assert want.std() > 2.0                      # a frame with structure, not a flat colour
    value = psnr(shown / 255.0, want / 255.0)
    assert value >= 40.0, value
