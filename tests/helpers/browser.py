"""The viewer's tests in a real browser: headless Chromium through chromedriver (the driver is
nerdf.bench.chromium), skipped with the reason where either is missing; a bundle folder served
the way python -m nerdf.runtime.viewer serves it; waiting for the page's first frame; nerdf-render's
PNG of one camera."""

from __future__ import annotations

import json
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from nerdf.bench.chromium import Chromium, find_chromium

# The page is ready (or failed) once this returns something truthy.
READY_JS = ("const v = window.nerdfViewer; return v && (v.error ? 'error: ' + v.error : "
            "(v.ready && v.viewer.drawn > 0))")


def chromium_or_skip(width: int = 400, height: int = 300) -> Chromium:
    """A started headless Chromium; pytest.skip naming what is missing when it cannot start."""
    if find_chromium() is None:
        pytest.skip("chromium and chromedriver are not installed (apt install chromium "
                    "chromium-driver)")
    return Chromium(width, height)


def wait_for_frame(browser: Chromium, url: str, timeout: float = 60.0) -> None:
    """Open the viewer at ``url`` and wait until it has drawn a frame (AssertionError with the
    page's own error message when it failed)."""
    browser.goto(url)
    state = browser.wait_for(READY_JS, timeout=timeout)
    assert state is True, state


@contextmanager
def static_server(folder: Path):
    """The bundle folder on a free loopback port (runtime.viewer's server): yields the base URL."""
    from nerdf.runtime.viewer import make_static_server

    server = make_static_server(folder, port=0, quiet=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


def nerdf_render_png(model: Path, camera: dict, folder: Path) -> np.ndarray:
    """nerdf-render's 8-bit frame of one camera (our JSON schema) as uint8 [H, W, 3]."""
    from nerdf.runtime.cli_render import main
    from nerdf.runtime.images import read_image

    folder.mkdir(parents=True, exist_ok=True)
    pose = folder / "camera.json"
    pose.write_text(json.dumps(camera))
    assert main([str(pose), "-m", str(model), "-o", str(folder / "frames"), "--quiet"]) == 0
    rgb = read_image(folder / "frames" / "frame_00000.png")
    return np.asarray(np.round(np.asarray(rgb) * 255.0), np.uint8)[..., :3]
