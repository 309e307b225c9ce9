"""The viewer page's files and the document it reads, and a static server for a web bundle.

nerdf-serve answers ``GET /`` (the page), its script and style sheet, and ``GET /viewer.json``
(``viewer_document``) from here; nerdf-export --web (export/web_bundle.py) copies the same files
into a static bundle, the page then in "client" mode. The page's files live in runtime/web/
(package data, no build step: plain HTML and an ES module).

    python -m nerdf.runtime.viewer DIR [--host 127.0.0.1] [--port 8000]

serves a bundle folder like ``python -m http.server``, plus the cross-origin isolation headers
(COOP same-origin, COEP require-corp) without which a browser gives WebAssembly no threads
(no SharedArrayBuffer), and the MIME types .mjs and .wasm need.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .cli_common import add_debug, add_quiet, run_command

WEB_DIR = Path(__file__).resolve().parent / "web"
# URL path -> (file in WEB_DIR, content type): the page's own files.
PAGE_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/viewer.js": ("viewer.js", "text/javascript; charset=utf-8"),
    "/viewer.css": ("viewer.css", "text/css; charset=utf-8"),
}
DOCUMENT_PATH = "/viewer.json"
# Cross-origin isolation: the page may then share memory with its WebAssembly threads.
ISOLATION_HEADERS = {
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Embedder-Policy": "require-corp",
    "Cross-Origin-Resource-Policy": "same-origin",
}
MIME_TYPES = {".mjs": "text/javascript", ".js": "text/javascript", ".wasm": "application/wasm",
              ".onnx": "application/octet-stream", ".json": "application/json"}
PATH_FRAMES = 120    # cameras of the path the page plays
PATH_FPS = 30.0


def page_file(path: str) -> tuple[bytes, str]:
    """(bytes, content type) of one of the page's files (a PAGE_FILES key)."""
    name, ctype = PAGE_FILES[path]
    return (WEB_DIR / name).read_bytes(), ctype


def _forward_focus(scene: Any) -> float:
    """How far in front of the camera a forward-facing capture's scene sits: the spiral's focus
    (camera_paths.focus_depth_from_bounds) for NDC scenes, mid-range for bounded ones."""
    from .camera_paths import focus_depth_from_bounds

    if scene.kind == "ndc":
        return focus_depth_from_bounds(scene.near, scene.far)
    return 0.5 * (scene.near + scene.far)


def _camera_path(model: Any, n_frames: int) -> dict | None:
    """The path nerdf-data make-path --model writes (camera_paths.capture_path over the training
    poses the model carries), as c2w matrices; None when the model has no training poses."""
    from .camera_paths import capture_path
    from .cameras import Camera
    from .checks import PoseError

    dist = model.scene.pose_distribution or {}
    base = model.default_camera
    if base is None or not dist.get("c2ws"):
        return None
    cams = [Camera(np.asarray(c), base.fx, base.fy, base.cx, base.cy, base.width, base.height)
            for c in dist["c2ws"]]
    try:
        shape, path = capture_path(cams, model.scene.kind, model.scene.near, model.scene.far,
                                   n_frames=n_frames)
    except (PoseError, ValueError):    # poses that make no path (one camera, parallel axes)
        return None
    return {"shape": shape, "fps": PATH_FPS, "c2ws": [c.c2w.tolist() for c in path]}


def viewer_document(model: Any, n_frames: int = PATH_FRAMES) -> dict[str, Any]:
    """What the page needs to know about a model (served as /viewer.json, written into a bundle):
    the default camera (full pinhole form), the training-pose statistics without their poses
    (the page scores poses with them), the focus depth, the camera path to play, the frame
    model's factor and the scene's kind and background."""
    from .cameras import Camera

    scene = model.scene
    cam = model.default_camera
    if cam is None:    # a model without a default camera: one at the origin, 60 degrees
        cam = Camera.from_fov(np.eye(4), 60.0, 640, 480)
    dist = {k: v for k, v in (scene.pose_distribution or {}).items() if k != "c2ws"} or None
    return {
        "camera": cam.to_dict(),
        "scene_kind": scene.kind,
        "background": list(scene.background),
        "pose_distribution": dist,
        "focus_depth": _forward_focus(scene),
        "path": _camera_path(model, n_frames),
        "upsample": int(model.upsample),
        "head": model.head,
    }


@functools.lru_cache(maxsize=4)
def document_bytes(model: Any) -> bytes:
    """viewer_document as compact JSON bytes, computed once per model."""
    return (json.dumps(viewer_document(model), separators=(",", ":"), allow_nan=False)
            + "\n").encode("utf-8")


# --------------------------------------------------------------------------- a bundle's server


class IsolatedHandler(http.server.SimpleHTTPRequestHandler):
    """SimpleHTTPRequestHandler plus ISOLATION_HEADERS and MIME_TYPES."""

    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, **MIME_TYPES}

    def end_headers(self) -> None:
        for key, value in ISOLATION_HEADERS.items():
            self.send_header(key, value)
        super().end_headers()

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base's name)
        if not getattr(self.server, "quiet", False):
            super().log_message(format, *args)


def make_static_server(folder: str | Path, host: str = "127.0.0.1", port: int = 8000,
                       quiet: bool = False) -> http.server.ThreadingHTTPServer:
    """A bound server of ``folder`` with the isolation headers; port 0 picks a free port."""
    folder = Path(folder)
    if not (folder / "index.html").is_file():
        raise FileNotFoundError(f"{folder}: no index.html (write a bundle with nerdf-export "
                                f"--web {folder})")
    handler = functools.partial(IsolatedHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer((host, port), handler)
    server.quiet = quiet
    return server


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerdf.runtime.viewer",
                                description="Serve a web bundle (nerdf-export --web DIR) with the "
                                "cross-origin isolation headers WebAssembly threads need.")
    p.add_argument("folder", help="the bundle folder")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 picks one)")
    add_quiet(p, "no per-request log lines")
    add_debug(p)
    args = p.parse_args(argv)
    return run_command("viewer", lambda: _serve(args), debug=args.debug)


def _serve(args) -> int:
    server = make_static_server(args.folder, args.host, args.port, args.quiet)
    host, port = server.server_address[:2]
    print(f"viewer: serving {args.folder} on http://{host}:{port}/", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
