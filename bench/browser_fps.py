"""The browser's frame rate against the native runtime's, on one pose of one model.

    python -m nerdf.bench.browser_fps MODEL.onnx -o OUT [--width 504] [--height 378] [--frames 3]

Writes OUT/web (the static bundle, export/web_bundle.py), then renders the model's default
camera (resized to width x height, as the viewer sizes it: centred, focal scaled with the height)

- natively: NerdfModel.render_camera (all physical cores, the runtime's default), one warm-up
  frame then ``--frames`` timed;
- in headless Chromium: the bundle's page (onnxruntime-web, WASM, its threads when the page is
  cross-origin isolated, as runtime/viewer.py serves it), one warm-up frame then ``--frames``
  timed in the page (performance.now around each render and draw);

and the PSNR of the browser's canvas against the native frame (8-bit both). Screenshots of the
bundle's page and of nerdf-serve's viewer page (the same model) go to OUT/browser_client.png and
OUT/browser_server.png; the figures to OUT/browser_fps.json (both FPS, the Chromium and
onnxruntime-web versions, the CPU: runtime/cpu.py describe).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from nerdf.runtime.cli_common import add_debug, add_output, positive_int, run_command
from nerdf.runtime.files import atomic_write, write_text_atomic

# Renders the given camera ``arguments[1]`` times in the page (after the warm-up frame the page
# drew on load); -> the milliseconds of each.
TIMED_FRAMES_JS = """
const [cam, n] = arguments;
const ms = [];
for (let i = 0; i < n; i++) {
  const t0 = performance.now();
  await window.nerdfViewer.renderPose(cam);
  ms.push(performance.now() - t0);
}
return ms;
"""
READY_JS = ("const v = window.nerdfViewer; return v && (v.error ? 'error: ' + v.error : "
            "(v.ready && v.viewer.drawn > 0))")


def viewer_camera(model: Any, width: int, height: int) -> dict:
    """The default camera at width x height as the page's Viewer.camera() makes it."""
    dc = model.default_camera
    s = height / dc.height
    return {"camera_to_world": dc.c2w.tolist(), "fx": dc.fx * s, "fy": dc.fy * s,
            "cx": width / 2, "cy": height / 2, "width": width, "height": height}


def native_fps(model: Any, camera: dict, frames: int) -> tuple[dict, np.ndarray]:
    """({fps, frame_ms, threads, providers}, the last frame's rgb) of NerdfModel.render_camera."""
    from nerdf.runtime.cameras import Camera

    cam = Camera(camera["camera_to_world"], camera["fx"], camera["fy"], camera["cx"],
                 camera["cy"], camera["width"], camera["height"])
    out = model.render_camera(cam)                       # warm-up
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        out = model.render_camera(cam)
        times.append(1000.0 * (time.perf_counter() - t0))
    return {"fps": 1000.0 * len(times) / sum(times), "frame_ms": times,
            "workers": model.workers, "providers": model.providers}, out["rgb"]


def _page(browser, url: str, timeout: float) -> None:
    browser.goto(url)
    state = browser.wait_for(READY_JS, timeout=timeout, interval=0.25)
    if state is not True:
        raise RuntimeError(f"{url}: {state}")


@contextlib.contextmanager
def _viewer_in_chromium(server, camera: dict, timeout: float):
    """Serve ``server`` on a thread and open its viewer page at the camera's size in headless
    Chromium; yields the browser once the page is ready, then stops both."""
    from nerdf.bench.chromium import Chromium

    threading.Thread(target=server.serve_forever, daemon=True).start()
    w, h = camera["width"], camera["height"]
    try:
        with Chromium(w + 40, h + 160) as browser:
            browser.set_script_timeout(timeout)
            _page(browser, f"http://127.0.0.1:{server.server_address[1]}/?w={w}&h={h}", timeout)
            yield browser
    finally:
        server.shutdown()
        server.server_close()


def _save_screenshot(browser, path: Path) -> None:
    shot = browser.screenshot()
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(shot), suffix=".png")


def browser_fps(bundle: Path, camera: dict, frames: int, out: Path, timeout: float
                ) -> tuple[dict, np.ndarray]:
    """({fps, frame_ms, backend, version, cross_origin_isolated}, the canvas) of the bundle's
    page in headless Chromium; its screenshot saved as out/browser_client.png."""
    from nerdf.bench.chromium import canvas_rgb
    from nerdf.runtime.viewer import make_static_server

    with _viewer_in_chromium(make_static_server(bundle, port=0, quiet=True), camera,
                             timeout) as browser:
        times = browser.execute(TIMED_FRAMES_JS, camera, frames)
        canvas = canvas_rgb(browser)
        _save_screenshot(browser, out / "browser_client.png")
        info = browser.execute("return [window.nerdfViewer.backend, self.crossOriginIsolated,"
                               " navigator.hardwareConcurrency]")
        version = browser.version
    return {"fps": 1000.0 * len(times) / sum(times), "frame_ms": times, "backend": info[0],
            "cross_origin_isolated": info[1], "hardware_concurrency": info[2],
            "chromium": version}, canvas


def server_page_screenshot(model: Any, camera: dict, out: Path, timeout: float) -> dict:
    """nerdf-serve's viewer page on the same model: a screenshot (out/browser_server.png) and
    its frame rate over a few frames of the camera path (frames from POST /render?session=)."""
    from nerdf.runtime.serve import make_server

    with _viewer_in_chromium(make_server(model, port=0, quiet=True), camera, timeout) as browser:
        times = browser.execute(TIMED_FRAMES_JS, camera, 2)
        _save_screenshot(browser, out / "browser_server.png")
    return {"fps_same_pose": 1000.0 * len(times) / sum(times), "frame_ms": times}


def run(model_path: Path, out: Path, width: int, height: int, frames: int,
        timeout: float) -> dict:
    import onnxruntime

    from nerdf.export.web_bundle import ORT_WEB_VERSION, write_bundle
    from nerdf.runtime import cpu
    from nerdf.runtime.images import to_uint8
    from nerdf.runtime.metrics import psnr
    from nerdf.runtime.model import NerdfModel

    out.mkdir(parents=True, exist_ok=True)
    bundle = write_bundle(model_path, out / "web")
    model = NerdfModel.open(model_path)
    camera = viewer_camera(model, width, height)
    native, rgb = native_fps(model, camera, frames)
    browser, canvas = browser_fps(Path(bundle["folder"]), camera, frames, out, timeout)
    server_page = server_page_screenshot(model, camera, out, timeout)
    report = {
        "model": model_path.name, "frame": f"{width}x{height}", "frames_timed": frames,
        "upsample": model.upsample,
        "browser": browser, "onnxruntime_web": ORT_WEB_VERSION,
        "native": {**native, "onnxruntime": onnxruntime.__version__,
                   "threads": cpu.physical_cores()},
        "browser_over_native": browser["fps"] / native["fps"],
        "psnr_browser_vs_native_db": psnr(canvas / 255.0, to_uint8(rgb) / 255.0),
        "server_page": server_page,
        "bundle_mb": bundle["size_mb"],
        "cpu": cpu.describe(), "python": platform.python_version(),
        "screenshots": ["browser_client.png", "browser_server.png"],
    }
    write_text_atomic(out / "browser_fps.json", json.dumps(report, indent=1) + "\n")
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerdf.bench.browser_fps",
                                description="Browser (onnxruntime-web in headless Chromium) "
                                "against native frame rate of one model at one pose.")
    p.add_argument("model", help="model file (scene.onnx)")
    add_output(p, "folder for the bundle, screenshots and browser_fps.json", required=True)
    p.add_argument("--width", type=positive_int, default=504, help="frame width (default 504)")
    p.add_argument("--height", type=positive_int, default=378, help="frame height (default 378)")
    p.add_argument("--frames", type=positive_int, default=3, help="timed frames each (default 3)")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="seconds the page may take for its frames (default 600)")
    add_debug(p)
    args = p.parse_args(argv)
    return run_command("browser_fps", lambda: _report(args), debug=args.debug)


def _report(args) -> int:
    report = run(Path(args.model), Path(args.output), args.width, args.height, args.frames,
                 args.timeout)
    b, n = report["browser"], report["native"]
    print(f"{report['model']} at {report['frame']}: browser {b['fps']:.3f} fps ({b['backend']}, "
          f"Chromium {b['chromium']}), native {n['fps']:.3f} fps (onnxruntime "
          f"{n['onnxruntime']}, {n['workers']} workers): browser/native "
          f"{report['browser_over_native']:.2f}; PSNR browser vs native "
          f"{report['psnr_browser_vs_native_db']:.1f} dB; bundle {report['bundle_mb']:.1f} MB; "
          f"CPU {report['cpu']['cpu_model']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
