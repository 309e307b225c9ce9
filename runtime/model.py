"""A nerdf model file opened for rendering: numpy + onnxruntime only (no torch).

    model = NerdfModel.open("scene.onnx", provider="cpu", threads=2)
    out = model.render_camera(model.default_camera)      # rgb [H,W,3], depth [H,W], opacity [H,W]

The graph (see ``contract``) does all NeRDF maths; this module checks that a file is a nerdf model
of a version it reads, picks the execution provider (and refuses onnxruntime's silent fallback to
CPU when a GPU was asked for), generates pinhole rays chunk by chunk and runs them.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from . import contract, cpu
from .cameras import Camera, rays_for_pixels
from .cli_common import CommandFailure
from .contract import SceneInfo
from .upsampling import HALO, bands, frame_rays, lowres_camera

# Rays per onnxruntime call. Peak memory grows linearly with it (onnxruntime keeps ~25 KB of
# intermediates per ray for the paper's D=8, W=384 student: the [chunk, 1135] encoding, its
# pieces and the [chunk, W] activations) while CPU throughput is flat, or better, below ~16k rays.
# Measured peak RSS of a 504x378 render (D=8, W=384): ~0.16 GB at 4096 rays per call, ~0.44 GB at
# 16384, ~1.9 GB at 65536. GPU providers want larger chunks: pass chunk= / --chunk.
DEFAULT_CHUNK = 8192

# Our provider names -> onnxruntime's, and the list handed to the session for each. CPU is always
# last so that single nodes a GPU provider cannot run still run (that is not a silent fallback:
# the requested provider must still be the session's first one, checked in open()).
PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
}
_SESSION_PROVIDERS = {
    "cpu": ["CPUExecutionProvider"],
    "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],
    "tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"],
    "openvino": ["OpenVINOExecutionProvider", "CPUExecutionProvider"],
}
# "auto" takes the first available of these. TensorRT is left out on purpose: it compiles an
# engine when the session starts (minutes for a new model), which nobody should get unasked.
AUTO_ORDER = ("cuda", "openvino", "cpu")
PROVIDER_CHOICES = (*PROVIDERS, "auto")

# How a CPU session uses several threads. "ops": onnxruntime splits each operator across its
# intra-op threads (one call at a time); "chunks": one intra-op thread, and that many calls at
# once on different chunks of the frame (onnxruntime's run releases the GIL). Measured on a
# 2-core AMD EPYC (BENCHMARKS.md issue 24): on an idle machine the two tie for per-ray models;
# with another job on one core, "ops" fell below one thread (0.45 -> 0.33 FPS, a small per-ray
# student at 504x378) and "chunks" did not (0.50). A frame model's bands each recompute a halo,
# so "chunks" costs it a third more work (16.6 FPS against 19.1 with "ops", x8). "auto": "chunks"
# for per-ray models on CPU with several threads, "ops" for frame models and GPU providers.
PARALLEL_CHOICES = ("auto", "ops", "chunks")



def session_options(threads: int | None = None) -> ort.SessionOptions:
    """The one onnxruntime configuration every nerdf session uses (the runtime's model, the
    exporter's parity check, the benchmarks): all graph optimisations, ``threads`` intra-op
    threads (None: one per physical core), one inter-op thread (a NeRDF graph is one chain of
    ops), warnings off (provider fallback is reported by NerdfModel.open itself)."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    if threads is not None:
        opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    return opts



def run_rays(session: ort.InferenceSession, rays_o: np.ndarray, rays_d: np.ndarray,
             chunk: int) -> dict[str, np.ndarray]:
    """The one chunked run of a nerdf graph: float32 rays [N, 3] through ``session``, ``chunk``
    rays per call -> {"rgb": [N, 3], "depth": [N], "opacity": [N]} float32 (outputs preallocated,
    so memory is the outputs plus one chunk's intermediates)."""
    n = rays_o.shape[0]
    out = {"rgb": np.empty((n, 3), np.float32), "depth": np.empty(n, np.float32),
           "opacity": np.empty(n, np.float32)}
    for i in range(0, n, chunk):
        values = session.run(list(contract.OUTPUTS),
                             {"rays_o": rays_o[i:i + chunk], "rays_d": rays_d[i:i + chunk]})
        for name, value in zip(contract.OUTPUTS, values):
            out[name][i:i + chunk] = value
    return out


class ModelError(ValueError):
    """A file is not a usable nerdf model (not ONNX, not ours, wrong version); names file and key."""


class ModelOutputError(CommandFailure):
    """A render gave values no image can hold (NaN, Inf, colour or opacity outside [0, 1]):
    nothing is written from it."""


# Slack on the [0, 1] range of colour and opacity (float rounding of the compositing).
RANGE_SLACK = 1e-3
PROBE_SIZE = (8, 6)


def check_outputs(out: dict[str, np.ndarray], where: str) -> None:
    """Raise ModelOutputError naming the output and how many values are bad, when a render's
    rgb, depth or opacity is not finite, or rgb / opacity leave [0, 1]."""
    for name in contract.OUTPUTS:
        value = out[name]
        bad = ~np.isfinite(value)
        if bad.any():
            raise ModelOutputError(f"{where}: the model's {name} is not finite at "
                                   f"{int(bad.sum())} of {value.size} values (NaN or Inf); "
                                   f"the model file is broken, nothing was written")
    for name in ("rgb", "opacity"):
        value = out[name]
        lo, hi = float(value.min(initial=0.0)), float(value.max(initial=0.0))
        if lo < -RANGE_SLACK or hi > 1.0 + RANGE_SLACK:
            raise ModelOutputError(f"{where}: the model's {name} leaves [0, 1] (range {lo:.3g} "
                                   f"to {hi:.3g}); the model file is broken, nothing was written")


class ProviderError(ValueError):
    """The requested execution provider is unknown, not installed, or did not become active."""


def available_providers() -> list[str]:
    """Our names of the providers this onnxruntime build offers (e.g. ["cpu"])."""
    have = set(ort.get_available_providers())
    return [name for name, ort_name in PROVIDERS.items() if ort_name in have]


def resolve_provider(provider: str) -> str:
    """Our provider name for a request ("auto" -> the best available); raises ProviderError."""
    name = str(provider).lower()
    if name not in PROVIDER_CHOICES:
        raise ProviderError(f"unknown provider {provider!r} (choose from {', '.join(PROVIDER_CHOICES)})")
    have = available_providers()
    if name == "auto":
        return next(p for p in AUTO_ORDER if p in have or p == "cpu")
    if name not in have:
        hint = " (install onnxruntime-gpu for cuda/tensorrt)" if name in ("cuda", "tensorrt") else ""
        raise ProviderError(f"provider {name!r} ({PROVIDERS[name]}) is not available in this "
                            f"onnxruntime build; available: {', '.join(have) or 'none'}{hint}")
    return name


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return (text.splitlines() or [type(err).__name__])[0][:300]


def _camera_from_dict(obj: dict, where: str) -> Camera:
    """A Camera from our JSON schema (full pinhole form directly; other forms via runtime.poses)."""
    keys = ("camera_to_world", "fx", "fy", "cx", "cy", "width", "height")
    try:
        if all(k in obj for k in keys):
            return Camera(obj["camera_to_world"], obj["fx"], obj["fy"], obj["cx"], obj["cy"],
                          obj["width"], obj["height"], str(obj.get("name", "")))
        from .poses import parse_camera_dict
        return parse_camera_dict(obj, None, where)
    except (ValueError, TypeError) as err:
        raise ModelError(f"{where}: {err}") from None


class NerdfModel:
    """An opened nerdf ONNX model. Use ``NerdfModel.open``; thread-safe for concurrent renders."""

    def __init__(self, session: ort.InferenceSession, metadata: dict[str, Any], path: Path,
                 provider: str, workers: int = 1) -> None:
        self.session = session
        # Calls run at once on different chunks ("chunks" parallelism); 1: one call at a time.
        self.workers = max(1, int(workers))
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        self._metadata = metadata
        self.path = path
        self.provider = provider
        self._default_camera: Camera | None = None
        self.warnings = precision_warnings(metadata, path)
        self.probe_result: dict[str, Any] | None = None
        dc = self.scene.default_camera
        if dc:
            self._default_camera = _camera_from_dict(dc, f"{path}: metadata scene.default_camera")

    # ----------------------------------------------------------------------------- opening

    @classmethod
    def open(cls, path: str | os.PathLike, provider: str = "cpu", threads: int | None = None,
             probe: bool = True, parallel: str = "auto") -> "NerdfModel":
        """Open and check a model file.

        Args:
            path: a .onnx file written by nerdf-export.
            provider: "cpu", "cuda", "tensorrt", "openvino" or "auto" (best available of
                AUTO_ORDER). A named provider must be the session's first provider afterwards,
                otherwise ProviderError: onnxruntime would silently run on CPU instead.
            threads: threads (None: every physical core this process may use,
                cpu.physical_cores()).
            parallel: how a CPU session uses them (PARALLEL_CHOICES): "ops", onnxruntime's
                intra-op threads; "chunks", that many one-thread calls at once on different
                chunks of a frame; "auto" (default): "chunks" on CPU with several threads.
            probe: render a few probe rays first and refuse a model whose outputs are not
                finite or out of range (ModelError); the result is kept in ``probe_result``.
        Raises:
            ModelError naming the file (and the metadata key) for anything but a nerdf model of a
            supported version; ProviderError for provider problems.
        """
        path = Path(path)
        name = resolve_provider(provider)
        if threads is not None and (isinstance(threads, bool) or int(threads) != threads
                                    or int(threads) < 1):
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        if parallel not in PARALLEL_CHOICES:
            raise ValueError(f"parallel must be one of {', '.join(PARALLEL_CHOICES)}, got "
                             f"{parallel!r}")
        if not path.is_file():
            raise ModelError(f"{path}: model file not found")
        n_threads = int(threads) if threads is not None else cpu.physical_cores()
        chunks = name == "cpu" and n_threads > 1 and parallel in ("auto", "chunks")
        opts = session_options(1 if chunks else n_threads)
        try:
            session = ort.InferenceSession(str(path), opts, providers=_SESSION_PROVIDERS[name])
        except Exception as err:  # onnxruntime raises its own exception types per failure
            raise ModelError(f"{path}: not a loadable ONNX model ({_first_line(err)})") from None
        active = session.get_providers()
        if not active or active[0] != PROVIDERS[name]:
            raise ProviderError(f"{path}: provider {name!r} ({PROVIDERS[name]}) did not become "
                                f"active (onnxruntime runs on {', '.join(active) or 'nothing'}); "
                                f"refusing to fall back silently")
        props = session.get_modelmeta().custom_metadata_map
        try:
            metadata = contract.decode_metadata(dict(props), source=str(path))
        except ValueError as err:
            raise ModelError(str(err)) from None
        inputs = [i.name for i in session.get_inputs()]
        outputs = [o.name for o in session.get_outputs()]
        if inputs != list(contract.INPUTS) or any(o not in outputs for o in contract.OUTPUTS):
            raise ModelError(f"{path}: graph inputs {inputs} / outputs {outputs} do not match the "
                             f"nerdf contract ({list(contract.INPUTS)} -> {list(contract.OUTPUTS)})")
        if chunks and parallel == "auto" and _upsample_factor(metadata) > 1:
            chunks = False   # a frame model: onnxruntime's own threads (see PARALLEL_CHOICES)
            session = ort.InferenceSession(str(path), session_options(n_threads),
                                           providers=_SESSION_PROVIDERS[name])
        model = cls(session, metadata, path, name, workers=n_threads if chunks else 1)
        if probe:
            model.probe_result = model.probe()
            if not model.probe_result["ok"]:
                raise ModelError(f"{path}: refused: {model.probe_result['problem']}")
        return model

    def probe(self) -> dict[str, Any]:
        """Render the default camera (or a stand-in) at PROBE_SIZE and check every output:
        -> {"ok", "pixels", "problem" (None when ok), "seconds"}."""
        import time

        cam = self._default_camera
        if cam is None:
            cam = Camera(np.eye(4), 6.0, 6.0, 4.0, 3.0, 8, 6)
        cam = cam.resized(*PROBE_SIZE)
        t0 = time.perf_counter()
        try:
            self.render_camera(cam)
        except ModelOutputError as err:
            problem = str(err).split(": ", 1)[-1].replace(", nothing was written", "")
            return {"ok": False, "pixels": cam.width * cam.height, "problem": problem,
                    "seconds": time.perf_counter() - t0}
        return {"ok": True, "pixels": cam.width * cam.height, "problem": None,
                "seconds": time.perf_counter() - t0}

    # ----------------------------------------------------------------------------- properties

    @property
    def metadata(self) -> dict[str, Any]:
        """Decoded metadata_props (``scene`` as a SceneInfo)."""
        return self._metadata

    def metadata_json(self) -> dict[str, Any]:
        """The metadata as plain JSON-able data (``scene`` as a dict)."""
        out = dict(self._metadata)
        out["scene"] = self.scene.to_dict()
        return out

    @property
    def scene(self) -> SceneInfo:
        return self._metadata["scene"]

    @property
    def world_from_file(self) -> np.ndarray | None:
        """[4, 4] similarity from the capture's frame to the model's (x_model = M @ x_file), or
        None when the model does not carry it (files exported before it was recorded, procedural
        scenes): poses in the capture's own files can then not be placed."""
        m = self.scene.world_from_file
        return None if m is None else np.asarray(m, np.float64)

    @property
    def upsample(self) -> int:
        """f of a frame model (one network evaluation per f x f pixels, upsampled in the
        graph; metadata "upsample"), 1 for a model that evaluates every ray."""
        return _upsample_factor(self._metadata)

    @property
    def head(self) -> str:
        return self._metadata["head"]

    @property
    def default_camera(self) -> Camera | None:
        """The camera stored in the scene metadata (None when the model has none)."""
        return self._default_camera

    @property
    def providers(self) -> list[str]:
        """onnxruntime's active providers, first one first (e.g. ["CPUExecutionProvider"])."""
        return list(self.session.get_providers())

    def __repr__(self) -> str:
        return f"NerdfModel({self.path.name!r}, head={self.head!r}, provider={self.provider!r})"

    # ----------------------------------------------------------------------------- rendering

    def _run(self, o: np.ndarray, d: np.ndarray) -> list[np.ndarray]:
        return self.session.run(list(contract.OUTPUTS), {"rays_o": o, "rays_d": d})

    def _each(self, fn, items: list) -> None:
        """fn(item) for every item: in order on this thread, or ``workers`` at a time."""
        if self.workers == 1 or len(items) < 2:
            for item in items:
                fn(item)
            return
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="nerdf-chunk")
        for _ in self._pool.map(fn, items):   # re-raises a worker's exception here
            pass

    def _chunk(self, n: int, chunk: int) -> int:
        """Rays per call: ``chunk``, or less so that every worker gets a share of n rays."""
        return max(1, min(chunk, -(-n // self.workers)))

    def render_rays(self, rays_o: np.ndarray, rays_d: np.ndarray, chunk: int = DEFAULT_CHUNK
                    ) -> dict[str, np.ndarray]:
        """Render world rays.

        Args:
            rays_o, rays_d: [N, 3] (any float dtype; run as float32). Directions need not be unit
                and may be zero; non-finite values raise ValueError.
            chunk: rays per onnxruntime call.
        Returns:
            {"rgb": [N, 3], "depth": [N], "opacity": [N]} float32.
        """
        chunk = _check_chunk(chunk)
        if self.upsample > 1:
            raise ValueError(f"{self.path.name} renders whole frames (upsample {self.upsample}): "
                             f"use render_camera, not single rays")
        with np.errstate(over="ignore"):  # beyond float32: Inf, refused below with a clear error
            o = np.ascontiguousarray(rays_o, dtype=np.float32)
            d = np.ascontiguousarray(rays_d, dtype=np.float32)
        if o.ndim != 2 or o.shape[1] != 3 or o.shape != d.shape:
            raise ValueError(f"rays_o and rays_d must both be [N, 3], got {o.shape} and {d.shape}")
        # The graph is finite for every finite float32 ray (zero-length directions included), so
        # only NaN / Inf can make NaN: say so instead (values beyond float32 become Inf above).
        if not (np.isfinite(o).all() and np.isfinite(d).all()):
            raise ValueError("rays_o and rays_d must be finite in float32 (got NaN, Inf or "
                             "|x| > 3.4e38)")
        if self.workers == 1:
            out = run_rays(self.session, o, d, chunk)
        else:
            n = o.shape[0]
            out = {"rgb": np.empty((n, 3), np.float32), "depth": np.empty(n, np.float32),
                   "opacity": np.empty(n, np.float32)}
            step = self._chunk(n, chunk)

            def one(i: int) -> None:
                part = run_rays(self.session, o[i:i + step], d[i:i + step], step)
                for key, value in part.items():
                    out[key][i:i + step] = value
            self._each(one, list(range(0, n, step)))
        check_outputs(out, self.path.name)
        return out

    def render_camera(self, cam: Camera, chunk: int = DEFAULT_CHUNK) -> dict[str, np.ndarray]:
        """Render a pinhole camera; rays are generated per chunk, so memory stays bounded by
        ``chunk`` (plus the output images) however large the frame.

        Returns:
            {"rgb": [H, W, 3], "depth": [H, W], "opacity": [H, W]} float32, row-major pixels.
        """
        chunk = _check_chunk(chunk)
        if self.upsample > 1:
            return self._render_frame(cam, chunk)
        h, w = cam.height, cam.width
        n = h * w
        rgb = np.empty((n, 3), np.float32)
        depth = np.empty(n, np.float32)
        opacity = np.empty(n, np.float32)
        step = self._chunk(n, chunk)

        def one(i: int) -> None:
            idx = np.arange(i, min(i + step, n))
            u = (idx % w) + 0.5
            v = (idx // w) + 0.5
            o, d = rays_for_pixels(cam, u, v)
            c_rgb, c_depth, c_opacity = self._run(o.astype(np.float32), d.astype(np.float32))
            rgb[i:i + len(idx)] = c_rgb
            depth[i:i + len(idx)] = c_depth
            opacity[i:i + len(idx)] = c_opacity
        self._each(one, list(range(0, n, step)))
        out = {"rgb": rgb.reshape(h, w, 3), "depth": depth.reshape(h, w),
               "opacity": opacity.reshape(h, w)}
        check_outputs(out, self.path.name)
        return out

    def _render_frame(self, cam: Camera, chunk: int) -> dict[str, np.ndarray]:
        """A frame model's render: low-resolution bands of about ``chunk`` rays, each with HALO
        extra rows on both sides so that the cropped bands join into the whole-frame result."""
        f = self.upsample
        low = lowres_camera(cam, f)
        halo = int((self._metadata.get("upsample") or {}).get("halo", HALO))
        rows = max(1, chunk // max(1, low.width) - 2 * halo)
        if self.workers > 1:   # a band for each worker at least (each band recomputes its halo)
            rows = min(rows, max(1, -(-low.height // self.workers)))
        rgb = np.empty((low.height * f, low.width * f, 3), np.float32)
        depth = np.empty(rgb.shape[:2], np.float32)
        opacity = np.empty(rgb.shape[:2], np.float32)

        def one(band) -> None:
            (r0, r1), (a, b) = band
            o, d = frame_rays(cam, f, rows=(r0, r1))
            c_rgb, c_depth, c_opacity = self._run(o, d)
            keep, dest = slice(a * f, b * f), slice((r0 + a) * f, (r0 + b) * f)
            rgb[dest], depth[dest], opacity[dest] = c_rgb[keep], c_depth[keep], c_opacity[keep]
        self._each(one, bands(low.height, rows, halo))
        h, w = cam.height, cam.width
        out = {"rgb": np.ascontiguousarray(rgb[:h, :w]),
               "depth": np.ascontiguousarray(depth[:h, :w]),
               "opacity": np.ascontiguousarray(opacity[:h, :w])}
        check_outputs(out, self.path.name)
        return out


def _upsample_factor(metadata: dict[str, Any]) -> int:
    up = metadata.get("upsample")
    return int(up["factor"]) if isinstance(up, dict) and "factor" in up else 1


def precision_warnings(metadata: dict[str, Any], path: Path) -> list[str]:
    """Why this model's precision may be wrong for this CPU: an int8 graph chosen fast because
    the exporting CPU had VNNI or AMX runs here without either (then fp32 may be as fast and is
    more accurate)."""
    if metadata.get("precision") != "int8":
        return []
    choice = metadata.get("precision_choice")
    recorded = choice.get("cpu_flags", {}) if isinstance(choice, dict) else {}
    missing = cpu.missing_for(recorded) if recorded else []
    if not missing:
        return []
    return [f"{path.name}: int8 was chosen on a CPU with {', '.join(missing)} "
            f"({choice.get('cpu_model', 'unknown')}); this CPU ({cpu.cpu_model()}) has none of "
            f"them, so int8 may run no faster than fp32 here: re-export with --precision auto "
            f"on this machine"]


def _check_chunk(chunk: Any) -> int:
    if isinstance(chunk, bool) or int(chunk) != chunk or int(chunk) < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    return int(chunk)
