"""nerdf-serve: render a nerdf model over HTTP with bounded concurrency (torch-free).

    nerdf-serve MODEL [--host 127.0.0.1] [--port 8080] [--provider cpu] [--threads N]
                [--max-concurrency 2] [--max-body 65536] [--max-pixels 2000000]
                [--max-side 4096] [--queue-timeout 0.5] [--quiet]

Endpoints
    GET  /healthz                 200 {"status": "ok"}
    GET  /info                    the model's metadata as JSON (no absolute paths) plus a
                                  "server" section (limits, providers, formats)
    POST /render?format=png|exr&pose_frame=model|capture
                                  body: one camera in our JSON schema (docs/camera_json.md);
                                  missing fields come from the model's default camera. Its pose
                                  is in the model's frame (pose_frame=model, the default; auto
                                  means the same for this schema) or in the capture's frame
                                  (pose_frame=capture: mapped through the model's
                                  scene.world_from_file; 400 when the model has none).
                                  200 with image/png (8-bit, the bytes nerdf-render writes) or
                                  image/x-exr (float R, G, B, A = opacity, Z = depth), and the
                                  headers X-Nerdf-Render-Ms, X-Nerdf-Pose-Frame (the frame the
                                  pose was read in) and (when the model carries its
                                  training-pose statistics) X-Nerdf-Pose-Risk and
                                  X-Nerdf-Pose-Risk-Level (inside / outside / far:
                                  runtime/pose_stats.py: risk_level).
Every error is a JSON body {"error": "..."} that names the field or limit at fault.

Why the standard library (http.server.ThreadingHTTPServer) and not an ASGI stack: the edge image
carries numpy, onnxruntime and OpenImageIO only, and one more dependency tree (uvicorn, starlette,
pydantic, ...) would be most of the image's Python code for no gain here. A render takes
milliseconds to seconds inside onnxruntime, which releases the GIL, so a thread per connection
is not the bottleneck: the render slots are. Measured on the 2-core development machine: a
GET /healthz round trip takes ~0.7 ms (800-1000 requests/s with 1-8 clients), while a POST
/render of even a 48x32 frame of a tiny model spends ~5 ms rendering and ~13 ms encoding the PNG
(OpenImageIO writes through a temporary file); tests/test_serve.py prints requests/s and p50/p99
latency of 200 renders.

How load is bounded
- At most --max-concurrency renders run at once (a semaphore). A request that finds every slot
  busy waits at most --queue-timeout seconds for one, then gets 503 with Retry-After: 1, so the
  server never queues without bound and a client knows to back off.
- At most MAX_CONNECTIONS connections are handled at once; past that the server answers 503
  immediately without starting a thread.
- Each socket read/write times out after SOCKET_TIMEOUT_S (slow or stalled clients let go).
- Request bodies over --max-body bytes are refused (413) before they are parsed; frames wider or
  taller than --max-side (400) or with more than --max-pixels pixels (413) before rendering.
- Every response closes its connection (HTTP/1.1 with "Connection: close"): no thread sits idle on
  a keep-alive socket, and shutdown only waits for requests actually in progress.

Nothing in a request is ever used as a file path. The server binds 127.0.0.1 unless told
otherwise; the container passes --host 0.0.0.0 because port publishing needs it there.
SIGTERM / SIGINT stop accepting connections, let in-flight requests finish, and exit 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import select
import signal
import socket
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import numpy as np

from .cli_common import add_version, run_command

PROG = "nerdf-serve"
FORMATS = {"png": "image/png", "exr": "image/x-exr"}
MAX_CONNECTIONS = 64          # connections handled at once (each holds one thread)
SOCKET_TIMEOUT_S = 10.0       # per socket operation: a stalled client is let go after this
DRAIN_LIMIT = 1 << 20         # an over-limit body up to this size is read and discarded so the
#                               client sees the 413 instead of a connection reset
QUERY_KEYS = ("format", "pose_frame")   # POST /render's query parameters
ENDPOINTS = {"/healthz": ("GET", "HEAD"), "/info": ("GET", "HEAD"), "/render": ("POST",)}
_DISCONNECTS = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError)


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one request may ask of the server (see the module docstring)."""

    max_concurrency: int = 2
    max_body: int = 65536
    max_pixels: int = 2_000_000
    max_side: int = 4096
    queue_timeout: float = 0.5
    max_connections: int = MAX_CONNECTIONS
    socket_timeout: float = SOCKET_TIMEOUT_S


class HTTPError(Exception):
    """An answer other than 200: status, a message for the JSON body, extra headers."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status = int(status)
        self.message = message
        self.headers = headers or {}


# --------------------------------------------------------------------------- pure helpers


def _is_abs_path(text: str) -> bool:
    """True for strings that look like an absolute filesystem path or a file URL."""
    return (text.startswith(("/", "\\\\", "file:")) or
            (len(text) > 2 and text[0].isalpha() and text[1] == ":" and text[2] in "/\\"))


def public_json(value: Any) -> Any:
    """A JSON-able copy of metadata with absolute paths reduced to their file name.

    Dataclasses (SceneInfo) become dicts, numpy arrays lists, numpy scalars Python numbers, and
    non-finite floats None (JSON has no NaN). A model file must not tell a client where on the
    build machine it was made.
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, dict):
        return {str(k): public_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [public_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return public_json(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, str) and _is_abs_path(value):
        return Path(value.replace("\\", "/").removeprefix("file:")).name
    return value


def json_bytes(obj: Any) -> bytes:
    """Compact UTF-8 JSON with a trailing newline (curl-friendly)."""
    return (json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def parse_json_body(body: bytes) -> Any:
    """Request body -> JSON value; HTTPError 400 naming the problem (encoding, syntax, NaN)."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as err:
        raise HTTPError(400, f"request body is not UTF-8 text (byte {err.start})") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as err:
        raise HTTPError(400, f"request body is not valid JSON: {err.msg} at line {err.lineno} "
                             f"column {err.colno}") from None
    except ValueError as err:  # NaN / Infinity, refused by _reject_constant
        raise HTTPError(400, f"request body: {err}") from None
    except RecursionError:  # "[[[[...": a 64 kB body can nest deeper than json's stack allows
        raise HTTPError(400, "request body is not valid JSON: nested too deeply") from None


def parse_render_query(query: str) -> tuple[str, str]:
    """The query string of POST /render -> (image format, pose frame); "png" and "model" by
    default ("auto" is "model": the body is our camera JSON). HTTPError 400 otherwise."""
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise HTTPError(400, f"query string {query[:100]!r} is malformed") from None
    fmt, frame = "png", "model"
    seen = set()
    for key, value in pairs:
        if key not in QUERY_KEYS:
            raise HTTPError(400, f"unknown query parameter {key[:50]!r} (expected: "
                                 f"{', '.join(QUERY_KEYS)})")
        if key in seen:
            raise HTTPError(400, f"query parameter {key} is given more than once")
        seen.add(key)
        if key == "format":
            fmt = value.lower()
            if fmt not in FORMATS:
                raise HTTPError(400, f"format {value[:20]!r} is not supported "
                                     f"(expected one of: {', '.join(FORMATS)})")
        else:
            frame = value.lower()
            if frame not in ("auto", "model", "capture"):
                raise HTTPError(400, f"pose_frame {value[:20]!r} is not supported "
                                     f"(expected one of: auto, model, capture)")
            frame = "model" if frame == "auto" else frame
    return fmt, frame


def parse_query(query: str) -> str:
    """The query string of POST /render -> image format ("png" default); HTTPError 400 otherwise."""
    return parse_render_query(query)[0]


def check_resolution(width: int, height: int, limits: Limits) -> None:
    """HTTPError 400 when a side exceeds --max-side, 413 when the frame exceeds --max-pixels."""
    for field, side in (("width", width), ("height", height)):
        if side > limits.max_side:
            raise HTTPError(400, f"request body: {field} {side} exceeds this server's limit of "
                                 f"{limits.max_side} pixels per side (--max-side)")
    if width * height > limits.max_pixels:
        raise HTTPError(413, f"request body: width x height = {width}x{height} = "
                             f"{width * height} pixels exceeds this server's limit of "
                             f"{limits.max_pixels} pixels per frame (--max-pixels)")


def _scene_field(scene: Any, key: str) -> Any:
    if scene is None:
        return None
    if isinstance(scene, dict):
        return scene.get(key)
    return getattr(scene, key, None)


# --------------------------------------------------------------------------- the service


class RenderService:
    """Everything a request needs apart from HTTP: the model, the limits and the render slots.

    Thread-safe: onnxruntime sessions accept concurrent run() calls, and the counters are guarded
    by a lock.
    """

    def __init__(self, model: Any, limits: Limits, model_name: str = "model.onnx") -> None:
        from .images import encode_exr, encode_png  # OpenImageIO loads with the image module
        from .poses import parse_camera_dict, to_model_frame

        self.model = model
        self._to_model_frame = to_model_frame
        self.limits = limits
        self._encode_png, self._encode_exr = encode_png, encode_exr
        self._parse_camera = parse_camera_dict
        self._slots = threading.BoundedSemaphore(limits.max_concurrency)
        self._lock = threading.Lock()
        self.stats = {"requests": 0, "renders": 0, "busy": 0, "disconnects": 0, "errors": 0}
        scene = model.scene
        # The scene's own dict (as nerdf-render passes it), so both fill in missing fields alike.
        default = _scene_field(scene, "default_camera")
        self.default_camera = default if isinstance(default, dict) else model.default_camera
        dist = _scene_field(scene, "pose_distribution")
        self.pose_distribution = self._checked_distribution(dist)
        self.world_from_file = _scene_field(scene, "world_from_file")
        info = public_json(dict(model.metadata))
        info["server"] = {
            "model_file": Path(model_name).name,
            "providers": list(getattr(model, "providers", []) or []),
            "formats": list(FORMATS),
            # What pose_frame= accepts: "capture" only when the model carries world_from_file.
            "pose_frames": ["model", "capture"] if self.world_from_file is not None else ["model"],
            "pose_frame_default": "model",
            "limits": {k: v for k, v in dataclasses.asdict(limits).items()
                       if k in ("max_concurrency", "max_body", "max_pixels", "max_side",
                                "queue_timeout")},
        }
        self.info_body = json_bytes(info)

    def _checked_distribution(self, dist: Any) -> dict | None:
        """The training-pose statistics if present and usable (tried once on the default pose)."""
        if not isinstance(dist, dict) or not dist:
            return None
        from .pose_stats import pose_risk

        cam = self.model.default_camera
        try:
            pose_risk(dist, np.eye(4) if cam is None else np.asarray(cam.c2w))
        except (ValueError, KeyError, TypeError) as err:
            print(f"{PROG}: warning: scene.pose_distribution is unusable ({err}); "
                  f"X-Nerdf-Pose-Risk is disabled", file=sys.stderr)
            return None
        from .pose_stats import risk_level

        self._pose_risk, self._risk_level = pose_risk, risk_level
        return dist

    def count(self, key: str) -> None:
        with self._lock:
            self.stats[key] += 1

    def render(self, body: bytes, query: str) -> tuple[bytes, str, dict[str, str]]:
        """POST /render: request body and query -> (image bytes, content type, extra headers).

        Raises HTTPError for every client mistake and for "all render slots are busy" (503).
        """
        fmt, frame = parse_render_query(query)
        if frame == "capture" and self.world_from_file is None:
            raise HTTPError(400, "pose_frame=capture needs the model's scene.world_from_file, "
                                 "which this model does not carry; send the pose in the model's "
                                 "frame (pose_frame=model)")
        obj = parse_json_body(body)
        if frame == "capture" and isinstance(obj, dict) and "camera_to_world" not in obj:
            raise HTTPError(400, "request body: pose_frame=capture needs camera_to_world (the "
                                 "default camera's pose is in the model's frame)")
        try:
            cam = self._parse_camera(obj, self.default_camera, where="request body")
            if frame == "capture":
                cam = self._to_model_frame([cam], self.world_from_file, "request body")[0]
        except ValueError as err:  # PoseError and the Camera's own checks
            raise HTTPError(400, str(err)) from None
        check_resolution(cam.width, cam.height, self.limits)
        headers = {"X-Nerdf-Pose-Frame": frame}
        if self.pose_distribution is not None:
            try:
                risk = float(self._pose_risk(self.pose_distribution, cam.c2w))
                headers["X-Nerdf-Pose-Risk"] = f"{risk:.4f}"
                headers["X-Nerdf-Pose-Risk-Level"] = self._risk_level(risk)
            except ValueError:  # a pose the statistics cannot score: render it, say nothing
                pass

        if not self._slots.acquire(timeout=self.limits.queue_timeout):
            self.count("busy")
            raise HTTPError(503, f"all {self.limits.max_concurrency} render slots are busy; "
                                 f"retry later", {"Retry-After": "1"})
        try:
            t0 = time.perf_counter()
            out = self.model.render_camera(cam)
            render_ms = 1000.0 * (time.perf_counter() - t0)
            # Encoding stays inside the slot: it is CPU work proportional to the frame, too.
            if fmt == "png":
                data = self._encode_png(out["rgb"])
            else:
                data = self._encode_exr(out["rgb"], depth=out.get("depth"),
                                        opacity=out.get("opacity"))
        finally:
            self._slots.release()
        self.count("renders")
        headers["X-Nerdf-Render-Ms"] = f"{render_ms:.2f}"
        return data, FORMATS[fmt], headers


# --------------------------------------------------------------------------- HTTP plumbing


class Handler(BaseHTTPRequestHandler):
    """One connection, one request, one JSON or image answer; the connection then closes."""

    protocol_version = "HTTP/1.1"
    server_version = "nerdf-serve"
    sys_version = ""
    error_content_type = "application/json"
    server: "NerdfHTTPServer"

    def version_string(self) -> str:
        return self.server_version  # no Python version in the Server header

    def setup(self) -> None:
        self.timeout = self.server.service.limits.socket_timeout
        self._t0 = time.perf_counter()
        super().setup()
        self.server.track_idle(self.connection, True)

    def handle(self) -> None:
        try:
            super().handle()
        except _DISCONNECTS:
            self.close_connection = True
            self.server.service.count("disconnects")
            self.log_message("client disconnected: %s", self._request_label())

    # ---- responses

    def _request_label(self) -> str:
        return getattr(self, "requestline", "") or "-"

    def _respond(self, status: int, body: bytes, content_type: str,
                 headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)
        extra = f" render={headers['X-Nerdf-Render-Ms']}ms" if headers and \
            "X-Nerdf-Render-Ms" in headers else ""
        self.log_message('"%s" %d %dB %.1fms%s', self._request_label(), status, len(body),
                         1000.0 * (time.perf_counter() - self._t0), extra)

    def _error(self, err: HTTPError) -> None:
        self._respond(err.status, json_bytes({"error": err.message}), "application/json",
                      err.headers)

    def parse_request(self) -> bool:
        self.server.track_idle(self.connection, False)  # a request line arrived: it is work now
        if not super().parse_request():
            return False
        if self.request_version == "HTTP/0.9":  # a bare "GET /path" line: answer with a status
            self.send_error(505, "HTTP/0.9 requests are not supported; send HTTP/1.0 or 1.1")
            return False
        return True

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """http.server's own errors (bad request line, 501, 414, ...) as JSON bodies, too."""
        self.close_connection = True
        # http.server leaves the version at HTTP/0.9 when the request line did not parse, and
        # would then send the body without a status line; clients deserve a real response.
        if getattr(self, "request_version", "HTTP/0.9") == "HTTP/0.9":
            self.request_version = "HTTP/1.0"
        try:
            phrase = HTTPStatus(code).phrase
        except ValueError:
            phrase = "error"
        if not hasattr(self, "command") or self.command is None:
            self.command = ""
        self._error(HTTPError(code, message or phrase))

    def log_request(self, code: Any = "-", size: Any = "-") -> None:
        pass  # _respond logs one line per request, with its timing

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's name)
        if self.server.quiet:
            return
        sys.stderr.write(f"{self.address_string()} [{self.log_date_time_string()}] "
                         f"{format % args}\n")

    # ---- routing

    def _route(self) -> tuple[str, str]:
        """-> (path, query); HTTPError 404 / 405 for unknown paths and wrong methods."""
        parts = urlsplit(self.path)
        allowed = ENDPOINTS.get(parts.path)
        if allowed is None:
            raise HTTPError(404, f"no such endpoint {parts.path[:100]!r} (endpoints: GET /healthz, "
                                 f"GET /info, POST /render)")
        if self.command not in allowed:
            raise HTTPError(405, f"{self.command} is not allowed on {parts.path} "
                                 f"(use {' or '.join(allowed)})", {"Allow": ", ".join(allowed)})
        if parts.path != "/render" and parts.query:
            raise HTTPError(400, f"{parts.path} takes no query parameters")
        return parts.path, parts.query

    def _dispatch(self) -> None:
        service = self.server.service
        service.count("requests")
        try:
            path, query = self._route()
            if path == "/healthz":
                self._respond(200, json_bytes({"status": "ok"}), "application/json")
            elif path == "/info":
                self._respond(200, service.info_body, "application/json")
            else:
                body = self._read_body()
                data, ctype, headers = service.render(body, query)
                self._respond(200, data, ctype, headers)
        except HTTPError as err:
            self._error(err)
        except _DISCONNECTS + (TimeoutError,):
            raise  # handle() / http.server deal with these: nobody is left to answer
        except Exception as err:  # a bug or a failing provider: answer 500, keep serving
            service.count("errors")
            self.log_message("internal error on %s: %s: %s", self._request_label(),
                             type(err).__name__, err)
            self._error(HTTPError(500, f"internal error: {type(err).__name__}"))

    def _read_body(self) -> bytes:
        """The request body, within --max-body; 411 / 400 / 413 otherwise."""
        if self.headers.get("Transfer-Encoding"):
            raise HTTPError(411, "chunked request bodies are not accepted; send Content-Length")
        length_text = self.headers.get("Content-Length")
        if length_text is None:
            raise HTTPError(411, "POST /render needs a Content-Length header")
        try:
            length = int(length_text)
            if length < 0:
                raise ValueError
        except ValueError:
            raise HTTPError(400, f"Content-Length {length_text[:30]!r} is not a byte "
                                 f"count") from None
        limit = self.server.service.limits.max_body
        if length > limit:
            if length <= max(DRAIN_LIMIT, 4 * limit):
                self._drain(length)
            raise HTTPError(413, f"request body is {length} bytes, more than this server's limit "
                                 f"of {limit} bytes (--max-body)")
        body = self.rfile.read(length)
        if len(body) < length:
            raise ConnectionResetError("client closed the connection inside the request body")
        return body

    def _drain(self, length: int) -> None:
        """Read and drop an over-limit body so the client reads our 413 instead of a reset."""
        remaining = length
        while remaining > 0:
            chunk = self.rfile.read(min(remaining, 65536))
            if not chunk:
                return
            remaining -= len(chunk)

    do_GET = do_HEAD = do_POST = _dispatch

    def _not_allowed(self) -> None:
        self.server.service.count("requests")
        try:
            self._route()
            raise HTTPError(405, f"{self.command} is not allowed")
        except HTTPError as err:
            self._error(err)

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_TRACE = do_CONNECT = _not_allowed


class NerdfHTTPServer(ThreadingHTTPServer):
    """A thread per connection, at most limits.max_connections of them at once.

    Handler threads are not daemons and server_close() joins them: a shutdown lets the requests
    in progress finish.
    """

    daemon_threads = False
    block_on_close = True
    allow_reuse_address = True
    # listen() backlog: socketserver's default of 5 makes bursts of clients wait for SYN retries
    # (a second or more) instead of reaching the connection cap and its fast 503.
    request_queue_size = 128

    def __init__(self, address: tuple[str, int], service: RenderService, quiet: bool = False):
        self.service = service
        self.quiet = quiet
        self._active = 0
        self._active_lock = threading.Lock()
        self._idle: set[socket.socket] = set()  # connected, request line not read yet
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        with self._active_lock:
            full = self._active >= self.service.limits.max_connections
            if not full:
                self._active += 1
        if full:
            self._refuse(request)
            return
        try:
            super().process_request(request, client_address)
        except Exception:
            with self._active_lock:
                self._active -= 1
            raise

    def track_idle(self, sock: socket.socket, idle: bool) -> None:
        with self._active_lock:
            (self._idle.add if idle else self._idle.discard)(sock)

    def close_idle(self) -> None:
        """Hang up on connections that have sent nothing yet (for a prompt shutdown).

        A connection whose request is already waiting in its socket buffer is left alone: its
        handler thread has not read it yet, and will serve it.
        """
        with self._active_lock:
            idle = list(self._idle)
        for sock in idle:
            try:
                readable, _, _ = select.select([sock], [], [], 0)
                if not readable:
                    sock.shutdown(socket.SHUT_RDWR)
            except (OSError, ValueError):  # closed meanwhile
                pass

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._active_lock:
                self._active -= 1
                self._idle.discard(request)

    def _refuse(self, request: socket.socket) -> None:
        """Too many connections: a canned 503 without reading the request, then close."""
        self.service.count("busy")
        body = json_bytes({"error": "too many connections; retry later"})
        head = (f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(body)}\r\nRetry-After: 1\r\nConnection: close\r\n\r\n")
        try:
            request.settimeout(1.0)
            request.sendall(head.encode("ascii") + body)
        except OSError:
            pass
        self.shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """One line for a client that went away, a traceback only for real bugs."""
        err = sys.exc_info()[1]
        if isinstance(err, _DISCONNECTS + (TimeoutError,)):
            self.service.count("disconnects")
            return
        if not self.quiet:
            super().handle_error(request, client_address)


def make_server(model: Any, host: str = "127.0.0.1", port: int = 8080,
                limits: Limits | None = None, quiet: bool = False,
                model_name: str = "model.onnx") -> NerdfHTTPServer:
    """A bound (not yet serving) server for an opened model; port 0 picks a free port.

    Call ``serve_forever()`` to run it and ``shutdown()`` + ``server_close()`` to stop it.
    """
    service = RenderService(model, limits or Limits(), model_name)
    try:
        return NerdfHTTPServer((host, port), service, quiet=quiet)
    except OSError as err:
        raise OSError(f"cannot listen on {host}:{port}: {err.strerror or err}") from None


# --------------------------------------------------------------------------- command line


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text.replace("_", ""))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value
    return parse


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _port(text: str) -> int:
    value = _int_at_least(0)(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"must be <= 65535, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Serve renders of a nerdf model over HTTP: GET /healthz, "
        "GET /info, POST /render?format=png|exr with a camera JSON body (docs/camera_json.md).")
    add_version(p)
    p.add_argument("model", help="the model file (model.onnx written by nerdf-export)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1, loopback only; use 0.0.0.0 to "
                        "listen on every interface, as the container does)")
    p.add_argument("--port", type=_port, default=8080, help="TCP port (default 8080; 0 picks one)")
    p.add_argument("--provider", default="cpu",
                   help="onnxruntime execution provider: cpu, cuda, tensorrt, ... (default cpu)")
    p.add_argument("--threads", type=_int_at_least(1), default=None,
                   help="onnxruntime intra-op threads per render (default: all physical cores)")
    p.add_argument("--max-concurrency", type=_int_at_least(1), default=2,
                   help="renders in progress at once (default 2)")
    p.add_argument("--max-body", type=_int_at_least(1), default=65536,
                   help="largest request body in bytes (default 65536)")
    p.add_argument("--max-pixels", type=_int_at_least(1), default=2_000_000,
                   help="largest frame in pixels (default 2000000)")
    p.add_argument("--max-side", type=_int_at_least(1), default=4096,
                   help="largest frame width or height in pixels (default 4096)")
    p.add_argument("--queue-timeout", type=_seconds, default=0.5,
                   help="seconds a request waits for a free render slot before 503 (default 0.5)")
    p.add_argument("--quiet", action="store_true", help="no per-request log lines")
    p.add_argument("--debug", action="store_true", help="tracebacks for startup errors")
    return p


def _serve(args: argparse.Namespace) -> int:
    from .model import NerdfModel

    model = NerdfModel.open(args.model, provider=args.provider, threads=args.threads)
    for warning in model.warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr)
    limits = Limits(max_concurrency=args.max_concurrency, max_body=args.max_body,
                    max_pixels=args.max_pixels, max_side=args.max_side,
                    queue_timeout=args.queue_timeout)
    server = make_server(model, args.host, args.port, limits, quiet=args.quiet,
                         model_name=args.model)
    host, port = server.server_address[:2]
    shown = f"[{host}]" if ":" in str(host) else host
    print(f"{PROG}: serving {Path(args.model).name} ({', '.join(model.providers)}) on "
          f"http://{shown}:{port}", file=sys.stderr, flush=True)

    stopping = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        if stopping.is_set():  # a second signal: stop waiting for in-flight requests
            print(f"{PROG}: second {signal.Signals(signum).name}, exiting now", file=sys.stderr,
                  flush=True)
            os._exit(1)
        stopping.set()
        print(f"{PROG}: {signal.Signals(signum).name}: finishing requests in progress",
              file=sys.stderr, flush=True)
        # shutdown() waits for serve_forever to return, and that loop runs in this (main) thread.
        threading.Thread(target=server.shutdown, daemon=True).start()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, on_signal)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        server.close_idle()    # connections that sent nothing yet would hold the join below
        server.server_close()  # closes the listening socket, then joins the handler threads
    print(f"{PROG}: stopped", file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of nerdf-serve; returns the exit status (2 for bad arguments or model)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # argparse: --help (0) or a usage error (2)
        return 2 if stop.code else 0
    return run_command(PROG, lambda: _serve(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
