"""nerdf-serve: render a nerdf model over HTTP with bounded concurrency (torch-free).

    nerdf-serve MODEL [--host 127.0.0.1] [--port 8080] [--provider cpu] [--threads N]
                [--max-concurrency 2] [--max-queue 8] [--max-body 65536] [--max-pixels 2000000]
                [--max-side 4096] [--queue-timeout 0.5] [--max-connections 4096]
                [--max-per-address 32] [--header-timeout 5] [--quiet]

Endpoints
    GET  /                        the viewer page (runtime/viewer.py, runtime/web/): orbit, pan
                                  and dolly inside the training poses, play the camera path,
                                  depth; frames from POST /render?session=. It and its files
                                  (/viewer.js, /viewer.css, /viewer.json: viewer_document) are
                                  sent with the cross-origin isolation headers (COOP, COEP).
    GET  /healthz                 200 {"status": "ok", "model_probe": {...}} (the probe at open)
    GET  /info                    the model's metadata as JSON (no absolute paths) plus a
                                  "server" section (limits, providers, formats)
    POST /render?format=png|exr&pose_frame=model|capture&session=ID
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
                                  session=ID: the frames of one client's camera path; each
                                  is reprojected from the session's previous frame and only
                                  the pixels that cannot be trusted are rendered
                                  (runtime/reprojection.py; X-Nerdf-Evaluated-Fraction says
                                  how many). MAX_SESSIONS are kept, least recent dropped.
Every error is a JSON body {"error": "..."} that names the field or limit at fault.

The HTTP front is runtime/http_server.py: one asyncio event loop (standard library only: the
edge image carries numpy, onnxruntime and OpenImageIO, and an ASGI stack would be most of its
Python code). Idle and slow connections are suspended coroutines, never threads, so they cost no
render slot; /healthz and /info are answered on the loop while renders run in a thread pool
(onnxruntime releases the GIL).

How load is bounded (README "Serving on a shared network", status codes there)
- At most --max-concurrency renders run at once and --max-queue more wait, each at most
  --queue-timeout seconds; past either, 503 with Retry-After: 1 (at once when the queue is full).
  The slots and the queue are shared fairly between client addresses, cost counted in pixels
  (runtime/fair_share.py has the rule): an address alone may use them all; when they are full, a
  request from an address with less work in flight takes the place of the heaviest address's
  newest waiting request (which gets the 503); free slots go by start-time fair queuing on
  pixels; while several addresses are active one runs at most its share of the slots; and a
  frame over BAND_PIXELS renders in bands, between which its slot may pass to a lighter request.
  The checks of a render request (RenderService.prepare) run on the event loop, so its cost is
  known when it is admitted.
- At most --max-per-address connections from one client address and --max-connections from all;
  past either, a canned 503 without reading the request.
- The request head must arrive within --header-timeout seconds of connecting, the body within
  ConnectionLimits.body_timeout seconds, and a slow reader must take the answer within
  ConnectionLimits.write_timeout seconds (408 / close).
- Request bodies over --max-body bytes are refused (413) before they are parsed; frames wider or
  taller than --max-side or with more than --max-pixels pixels (413) before rendering; a
  Content-Type other than application/json is 415.
- Every response closes its connection ("Connection: close"); an error answer closes lingering
  (runtime/http_server.py), so a client still sending reads its 4xx / 503 instead of a reset.
- The model is probed at start (NerdfModel.open); every render's outputs are checked, and a bad
  one answers 500 with the reason.

Nothing in a request is ever used as a file path. The server binds 127.0.0.1 unless told
otherwise; the container passes --host 0.0.0.0 because port publishing needs it there.
SIGTERM / SIGINT stop accepting connections, let in-flight requests finish, and exit 0.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import numpy as np

from .cli_common import add_debug, add_quiet, add_threads, add_version, run_command
from .http_server import (
    MAX_LINGERING,
    ConnectionLimits,
    EventLoopHTTPServer,
    HTTPError,
    Request,
    Response,
    json_bytes,
    stderr_log,
)
from .model import PARALLEL_CHOICES, ModelOutputError
from .viewer import DOCUMENT_PATH, ISOLATION_HEADERS, PAGE_FILES, document_bytes, page_file

PROG = "nerdf-serve"
FORMATS = {"png": "image/png", "exr": "image/x-exr"}
DRAIN_LIMIT = 1 << 20         # an over-limit body up to this size is read and discarded so the
#                               client sees the 413 instead of a connection reset
QUERY_KEYS = ("format", "pose_frame", "session")   # POST /render's query parameters
MAX_SESSIONS = 8              # render sessions (reuse along a path) kept, least recent dropped
BAND_PIXELS = 16384           # a larger frame renders in bands of about this many pixels, and
#                               between two its slot may pass to a lighter address's request
#                               (runtime/fair_share.py): a small frame then waits for one band
#                               (two of the model's chunks), not for a whole large frame
ENDPOINTS = {"/healthz": ("GET", "HEAD"), "/info": ("GET", "HEAD"), "/render": ("POST",),
             # the viewer page (runtime/viewer.py): GET / and its files, and what it reads
             **{p: ("GET", "HEAD") for p in (*PAGE_FILES, DOCUMENT_PATH)}}


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one request may ask of the server (see the module docstring)."""

    max_concurrency: int = 2
    max_body: int = 65536
    max_pixels: int = 2_000_000
    max_side: int = 4096
    queue_timeout: float = 0.5
    max_queue: int = 8
    connections: ConnectionLimits = ConnectionLimits()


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


def parse_render_query(query: str) -> tuple[str, str, str | None]:
    """The query string of POST /render -> (image format, pose frame, session); "png", "model"
    and no session by default ("auto" is "model": the body is our camera JSON). A session is
    1-64 letters, digits, '-' or '_'. HTTPError 400 otherwise."""
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise HTTPError(400, f"query string {query[:100]!r} is malformed") from None
    fmt, frame, session = "png", "model", None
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
        elif key == "session":
            if not (1 <= len(value) <= 64 and value.replace("-", "").replace("_", "").isalnum()
                    and value.isascii()):
                raise HTTPError(400, f"session {value[:20]!r}: use 1-64 letters, digits, '-' "
                                     f"or '_'")
            session = value
        else:
            frame = value.lower()
            if frame not in ("auto", "model", "capture"):
                raise HTTPError(400, f"pose_frame {value[:20]!r} is not supported "
                                     f"(expected one of: auto, model, capture)")
            frame = "model" if frame == "auto" else frame
    return fmt, frame, session


def parse_query(query: str) -> str:
    """The query string of POST /render -> image format ("png" default); HTTPError 400 otherwise."""
    return parse_render_query(query)[0]


def check_resolution(width: int, height: int, limits: Limits) -> None:
    """HTTPError 413 (too large, one code for every size limit) when a side exceeds --max-side
    or the frame exceeds --max-pixels."""
    for field, side in (("width", width), ("height", height)):
        if side > limits.max_side:
            raise HTTPError(413, f"request body: {field} {side} exceeds this server's limit of "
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


@dataclasses.dataclass
class RenderJob:
    """One checked POST /render: the camera in the model's frame, the output format, the session
    and the headers known before rendering; ``pixels`` is what it costs (runtime/fair_share.py)."""

    cam: Any
    fmt: str
    session: str | None
    headers: dict[str, str]

    @property
    def pixels(self) -> int:
        return int(self.cam.width) * int(self.cam.height)


class RenderService:
    """Everything a request needs apart from HTTP: the model, the limits and the renders.

    Thread-safe: onnxruntime sessions accept concurrent run() calls, and the counters are guarded
    by a lock. Who may render when (the render slots and their queue) is NerdfApp's admission.
    """

    def __init__(self, model: Any, limits: Limits, model_name: str = "model.onnx") -> None:
        from .images import encode_exr, encode_png  # OpenImageIO loads with the image module
        from .poses import parse_camera_dict, to_model_frame

        self.model = model
        self._to_model_frame = to_model_frame
        self.limits = limits
        self._encode_png, self._encode_exr = encode_png, encode_exr
        self._parse_camera = parse_camera_dict
        self._lock = threading.Lock()
        self.stats = {"requests": 0, "renders": 0, "busy": 0, "disconnects": 0, "errors": 0}
        self._sessions: dict[str, tuple[Any, threading.Lock]] = {}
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

    def _render_in_session(self, session: str, cam) -> tuple[dict, float]:
        """A frame of a client's path (POST /render?session=ID): reprojected from the session's
        previous frame where that can be trusted (runtime/reprojection.py). At most
        MAX_SESSIONS sessions are kept; the least recently used one is dropped."""
        from .reprojection import FrameReuse

        with self._lock:
            entry = self._sessions.pop(session, None)
            if entry is None:
                entry = (FrameReuse(self.model), threading.Lock())
            self._sessions[session] = entry          # most recent last
            while len(self._sessions) > MAX_SESSIONS:
                self._sessions.pop(next(iter(self._sessions)))
        reuse, lock = entry
        with lock:                                   # one frame of a session at a time
            out = reuse.render(cam)
            return out, reuse.stats.per_frame[-1]

    def health(self) -> dict[str, Any]:
        """GET /healthz: the server answers, and what the model's probe at open found."""
        probe = getattr(self.model, "probe_result", None)
        return {"status": "ok" if probe is None or probe.get("ok") else "model_failed",
                "model_probe": probe}

    def render(self, body: bytes, query: str) -> tuple[bytes, str, dict[str, str]]:
        """POST /render without admission: request body and query -> (image bytes, content
        type, extra headers). HTTPError for every client mistake."""
        return self.run(self.prepare(body, query))

    def prepare(self, body: bytes, query: str) -> RenderJob:
        """The checks of POST /render before any render: query, JSON body, camera, pose frame,
        frame size (HTTPError 400 / 413), and the pose-risk headers. Cheap: NerdfApp runs it on
        the event loop, so the frame's cost is known at admission."""
        fmt, frame, session = parse_render_query(query)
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
        return RenderJob(cam, fmt, session, headers)

    def run(self, job: RenderJob) -> tuple[bytes, str, dict[str, str]]:
        """Render and encode a prepared job in one piece -> (image bytes, content type,
        headers). The caller holds a render slot."""
        return self.finish(job, [self.render_band(job)])

    def bands(self, job: RenderJob) -> list[RenderJob]:
        """The job as bands of whole rows of about BAND_PIXELS pixels each ([job] itself when
        small, in a session, or a frame model, whose bands need a halo). A band is the same
        camera with its principal point moved up by the band's first row, so its rays, hence
        its pixels, are the whole frame's (tested)."""
        cam = job.cam
        if job.session is not None or getattr(self.model, "upsample", 1) > 1 or \
                job.pixels <= BAND_PIXELS:
            return [job]
        rows = max(1, BAND_PIXELS // cam.width)
        return [dataclasses.replace(job, cam=dataclasses.replace(
                    cam, cy=cam.cy - r0, height=min(cam.height, r0 + rows) - r0))
                for r0 in range(0, cam.height, rows)]

    def render_band(self, job: RenderJob) -> tuple[dict, float | None, float]:
        """Render a job or one of its bands -> (outputs, evaluated fraction in a session or
        None, milliseconds). The caller holds a render slot."""
        t0 = time.perf_counter()
        evaluated = None
        if job.session is None:
            out = self.model.render_camera(job.cam)
        else:
            out, evaluated = self._render_in_session(job.session, job.cam)
        return out, evaluated, 1000.0 * (time.perf_counter() - t0)

    def finish(self, job: RenderJob, parts: list[tuple[dict, float | None, float]]
               ) -> tuple[bytes, str, dict[str, str]]:
        """The rendered bands joined and encoded -> (image bytes, content type, headers).
        The caller holds a render slot: encoding is CPU work proportional to the frame, too."""
        out = parts[0][0] if len(parts) == 1 else {
            key: np.concatenate([part[0][key] for part in parts], axis=0) for key in parts[0][0]}
        headers = dict(job.headers)
        if parts[0][1] is not None:
            headers["X-Nerdf-Evaluated-Fraction"] = f"{parts[0][1]:.4f}"
        if job.fmt == "png":
            data = self._encode_png(out["rgb"])
        else:
            data = self._encode_exr(out["rgb"], depth=out.get("depth"),
                                    opacity=out.get("opacity"))
        self.count("renders")
        headers["X-Nerdf-Render-Ms"] = f"{sum(part[2] for part in parts):.2f}"
        return data, FORMATS[job.fmt], headers


# --------------------------------------------------------------------------- HTTP


class NerdfApp:
    """Routing and limits of nerdf-serve's three endpoints over a RenderService: /healthz and
    /info are answered on the event loop at once; /render reads its body (within --max-body and
    the body deadline), is checked on the loop, waits for a render slot shared fairly between
    client addresses (runtime/fair_share.py) and renders in a pool of one thread a slot."""

    def __init__(self, service: RenderService) -> None:
        import concurrent.futures

        from .fair_share import FairShare

        self.service = service
        limits = service.limits
        # The slots and their queue; only the event loop touches it (no locks).
        self.fair = FairShare(limits.max_concurrency, limits.max_queue)
        self._wakeup = None   # the loop's timer for a slot held for a quiet address
        self.pool = concurrent.futures.ThreadPoolExecutor(limits.max_concurrency,
                                                          thread_name_prefix="render")

    def _route(self, method: str, target: str) -> tuple[str, str]:
        """-> (path, query); HTTPError 404 / 405 for unknown paths and wrong methods."""
        parts = urlsplit(target)
        allowed = ENDPOINTS.get(parts.path)
        if allowed is None:
            raise HTTPError(404, f"no such endpoint {parts.path[:100]!r} (endpoints: GET / (the "
                                 f"viewer), GET /healthz, GET /info, POST /render)")
        if method not in allowed:
            raise HTTPError(405, f"{method} is not allowed on {parts.path} "
                                 f"(use {' or '.join(allowed)})", {"Allow": ", ".join(allowed)})
        if parts.path not in ("/render", *PAGE_FILES) and parts.query:  # the page: ?w=&h=...
            raise HTTPError(400, f"{parts.path} takes no query parameters")
        return parts.path, parts.query

    async def __call__(self, request: Request) -> Response:
        import asyncio

        service = self.service
        service.count("requests")
        path, query = self._route(request.method, request.target)
        if path == "/healthz":
            return Response(200, json_bytes(service.health()))
        if path == "/info":
            return Response(200, service.info_body)
        if path in PAGE_FILES:
            return Response(200, *page_file(path), dict(ISOLATION_HEADERS))
        if path == DOCUMENT_PATH:
            return Response(200, document_bytes(service.model), headers=dict(ISOLATION_HEADERS))
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype and ctype != "application/json":
            raise HTTPError(415, f"Content-Type {ctype[:60]!r} is not accepted: POST /render "
                                 f"takes a camera as application/json")
        limit = service.limits.max_body
        body = await request.read_body(limit, max(DRAIN_LIMIT, 4 * limit))
        with self._failures_as_500(request.method, path):
            job = service.prepare(body, query)
        ticket = await self._slot(request.peer, job.pixels)
        loop = asyncio.get_running_loop()
        try:
            with self._failures_as_500(request.method, path):
                parts, bands = [], service.bands(job)
                for k, band in enumerate(bands):
                    if k:
                        await self._between_bands(ticket, bands[k - 1].pixels)
                    parts.append(await loop.run_in_executor(self.pool, service.render_band,
                                                            band))
                data, ctype, headers = await loop.run_in_executor(self.pool, service.finish,
                                                                  job, parts)
        finally:
            self.fair.release(ticket)
            self._arm_wakeup()
        return Response(200, data, ctype, headers)

    async def _between_bands(self, ticket, done: int) -> None:
        """Between two bands of a large frame: back to the queue, and on once the scheduler
        gives the slot back (at once unless a lighter address's request waits)."""
        import asyncio

        resumed = asyncio.get_running_loop().create_future()
        ticket.notify = lambda _ticket: resumed.done() or resumed.set_result(None)
        self.fair.between_bands(ticket, done)
        self._arm_wakeup()
        if ticket.state != "running":
            await resumed

    @contextlib.contextmanager
    def _failures_as_500(self, method: str, path: str):
        """HTTPError passes; a model's bad output or any other exception answers 500 and the
        server keeps serving."""
        try:
            yield
        except HTTPError:
            raise
        except ModelOutputError as err:  # the model produced garbage: say so, keep serving
            self.service.count("errors")
            raise HTTPError(500, f"model failure: {err}") from None
        except Exception as err:  # a bug or a failing provider: answer 500, keep serving
            self.service.count("errors")
            print(f"{PROG}: internal error on {method} {path}: "
                  f"{type(err).__name__}: {err}", file=sys.stderr)
            raise HTTPError(500, f"internal error: {type(err).__name__}") from None

    async def _slot(self, peer: str, pixels: int):
        """Wait for a render slot (fair share between addresses, by pixels) -> its ticket, to
        be released after the render. 503 with Retry-After when the queue is full for this
        address, when a lighter address pushed this request out, or after --queue-timeout."""
        import asyncio

        limits = self.service.limits
        granted = asyncio.get_running_loop().create_future()

        def notify(_ticket) -> None:
            if not granted.done():
                granted.set_result(None)

        ticket = self.fair.admit(peer, pixels, notify)
        try:
            if ticket.state == "queued":
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(granted, limits.queue_timeout)
        except BaseException:   # cancelled while waiting: give the place or the slot back
            if ticket.state == "running":
                self.fair.release(ticket)
            raise
        finally:
            if ticket.state == "queued":
                self.fair.cancel(ticket)
        self._arm_wakeup()
        if ticket.state == "running":
            return ticket
        self.service.count("busy")
        reason = {
            "full": f"all {limits.max_concurrency} render slots are busy and "
                    f"{limits.max_queue} requests wait; retry later",
            "pushed_out": "render slots are busy: this request was pushed out of the queue by "
                          "a client with less work in flight (fair share by pixels); retry later",
        }.get(ticket.reason, f"all {limits.max_concurrency} render slots are busy; retry later")
        raise HTTPError(503, reason, {"Retry-After": "1"})

    def _arm_wakeup(self) -> None:
        """Call the scheduler again when a slot held for a quiet address may be released."""
        import asyncio

        delay = self.fair.wakeup()
        if self._wakeup is not None:
            self._wakeup.cancel()
            self._wakeup = None
        if delay is not None:
            def wake() -> None:
                self._wakeup = None
                self.fair.dispatch()
                self._arm_wakeup()
            self._wakeup = asyncio.get_running_loop().call_later(delay + 0.001, wake)


class NerdfServer(EventLoopHTTPServer):
    """The event-loop server with its RenderService (``.service``) and render pool."""

    def __init__(self, address: tuple[str, int], service: RenderService, quiet: bool = False):
        self.service = service
        self.quiet = quiet
        self.nerdf_app = NerdfApp(service)
        super().__init__(address, self.nerdf_app, service.limits.connections,
                         log=None if quiet else stderr_log)

    def server_close(self) -> None:
        super().server_close()
        self.nerdf_app.pool.shutdown(wait=True)


def make_server(model: Any, host: str = "127.0.0.1", port: int = 8080,
                limits: Limits | None = None, quiet: bool = False,
                model_name: str = "model.onnx") -> NerdfServer:
    """A bound (not yet serving) server for an opened model; port 0 picks a free port.

    Call ``serve_forever()`` to run it and ``shutdown()`` + ``server_close()`` to stop it.
    """
    service = RenderService(model, limits or Limits(), model_name)
    try:
        return NerdfServer((host, port), service, quiet=quiet)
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
    add_threads(p, "threads per render")
    p.add_argument("--parallel", choices=PARALLEL_CHOICES, default="auto",
                   help="how the CPU threads are used: chunks (several one-thread calls on "
                        "parts of a frame at once), ops (onnxruntime splits each operator) or "
                        "auto (default: chunks with several threads)")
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
    p.add_argument("--max-queue", type=_int_at_least(0), default=8,
                   help="renders that may wait for a slot; past this 503 at once (default 8)")
    conn = ConnectionLimits()
    p.add_argument("--max-connections", type=_int_at_least(1), default=conn.max_connections,
                   help=f"connections open at once, all clients (default {conn.max_connections})")
    p.add_argument("--max-per-address", type=_int_at_least(1), default=conn.max_per_address,
                   help=f"connections open at once from one client address (default "
                        f"{conn.max_per_address})")
    p.add_argument("--header-timeout", type=_seconds, default=conn.header_timeout,
                   help=f"seconds from connecting to the end of the request head, then 408 "
                        f"(default {conn.header_timeout:g})")
    add_quiet(p, "no per-request log lines")
    add_debug(p)
    return p


def open_file_budget(wanted: int) -> int:
    """Raise the open-file soft limit towards ``wanted`` + a margin (within the hard limit) and
    return how many connections it allows: each holds one descriptor, and accept() failing with
    EMFILE would refuse clients without an answer."""
    import resource

    # the model, the listening socket, logs, the render threads' files; and the answered
    # connections that linger before closing (not counted as open)
    margin = 64 + MAX_LINGERING
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = wanted + margin if hard == resource.RLIM_INFINITY else min(hard, wanted + margin)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    return wanted if soft == resource.RLIM_INFINITY else max(1, min(wanted, soft - margin))


def _serve(args: argparse.Namespace) -> int:
    from .model import NerdfModel

    model = NerdfModel.open(args.model, provider=args.provider, threads=args.threads,
                            parallel=args.parallel)
    for warning in model.warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr)
    max_connections = open_file_budget(args.max_connections)
    if max_connections < args.max_connections:
        print(f"{PROG}: warning: the open-file limit allows {max_connections} connections, not "
              f"--max-connections {args.max_connections}", file=sys.stderr)
    limits = Limits(max_concurrency=args.max_concurrency, max_body=args.max_body,
                    max_pixels=args.max_pixels, max_side=args.max_side,
                    queue_timeout=args.queue_timeout, max_queue=args.max_queue,
                    connections=dataclasses.replace(
                        Limits.connections, max_connections=max_connections,
                        max_per_address=args.max_per_address,
                        header_timeout=args.header_timeout))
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
        server.serve_forever()   # returns once idle connections are closed and requests done
    finally:
        server.server_close()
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
