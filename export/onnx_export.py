"""Export a NeRDF student (or the NeLF baseline, or a NeRF-MLP teacher) as one ONNX graph.

    module.forward(rays_o [N,3], rays_d [N,3]) -> {"rgb", "depth", "opacity", ...}
        --wrap--> (rgb [N,3], depth [N], opacity [N])  --torch.onnx.export-->  scene.onnx

Encoding, MLP, Fourier decoding and compositing all run inside the graph; the scene constants are
folded in. ``metadata_props`` follow ``nerdf.runtime.contract``. A file is only written once the
graph, run by onnxruntime (CPU, ORT_ENABLE_ALL: what users run), reproduces PyTorch on random rays
of the scene's frustum (and on held-out camera rays when given) to ``PARITY_TOL`` in rgb.
``int8=True`` also writes a dynamically quantised copy (MLP weights int8, MatMul only) and reports
what the quantisation costs.
"""

from __future__ import annotations

import collections
import io
import json
import logging
import math
import os
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, numpy_helper
from torch import nn

from nerdf.runtime import contract, cpu
from nerdf.runtime.cameras import Camera, camera_rays, rays_for_pixels
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.files import temp_beside
from nerdf.runtime.metrics import psnr
from nerdf.runtime.model import run_rays, session_options
from nerdf.runtime.timing import best_of
from nerdf.runtime.upsampling import HALO, frame_rays

from nerdf.export.tables import (TABLE_FORMATS, TABLE_LOSS_DB, TABLE_VS_FP32_DB, compress_tables,
                                 table_initializers)

PARITY_TOL = 1e-4        # fp32 max |rgb_onnx - rgb_torch| allowed (DESIGN section 3)
PARITY_RAYS = 4096
TRACE_RAYS = 64
EVAL_CHUNK = 16384
BENCH_SIZE = (128, 96)
# Frustum margin and origin jitter for the random parity rays: a little outside what the default
# camera sees, so rays near the image border (and slightly beyond) are covered too.
FRUSTUM_MARGIN = 0.1
ORIGIN_JITTER = 0.05
# --precision auto: int8 ships only when it is faster here and loses at most this much PSNR.
PRECISION_LOSS_DB = 0.3
# Without images to score against, int8 must match the fp32 render this closely instead: extra
# noise of MSE e on a model of MSE m costs 10 log10(1 + e/m) dB, <= 0.3 dB when e <= 0.072 m,
# i.e. PSNR(int8 vs fp32) >= PSNR(model) + 11.4 dB; for models up to 35 dB that is 46.4 dB.
PRECISION_VS_FP32_DB = 46.4
PRECISION_TIMING_RAYS = 16384
PRECISIONS = ("fp32", "int8", "auto", "fp16")
# fp16 (weights and arithmetic; inputs and outputs stay float32): for GPU providers, where it
# halves memory traffic. Its parity bound against PyTorch float32 (issue 15).
PARITY_TOL_FP16 = 1e-3
# quantize_dynamic names the nodes it creates from these; kept so the report can tell them apart.
_QUANT_PREFIX = "nerdf_mlp_"


class ExportError(RuntimeError):
    """The export could not produce a correct graph (nothing was written); the message says why."""


class GraphOutputs(nn.Module):
    """What goes into the graph: forward(rays_o, rays_d) -> (rgb, depth, opacity), nothing else.

    The wrapped module's extra outputs (coefficients, weights) are dropped so the exporter prunes
    everything that only they need.
    """

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, rays_o: torch.Tensor, rays_d: torch.Tensor):
        if upsample_factor(self.module) > 1:  # a frame model: rays [h, w, 3] -> frame [fh, fw]
            from nerdf.train.upsampler import render_frame
            out = render_frame(self.module, rays_o, rays_d)
            return out["rgb"], out["depth"], out["opacity"]
        out = self.module(rays_o, rays_d)
        if isinstance(out, dict):
            return out["rgb"], out["depth"], out["opacity"]
        rgb, depth, opacity = out[:3]  # modules that already return the contract's tuple
        return rgb, depth, opacity


def upsample_factor(module: nn.Module) -> int:
    """f of a student that renders frames from an f-times smaller ray map (1: one ray a pixel)."""
    return int(getattr(module, "upsampler", None).factor) if getattr(module, "upsampler", None) \
        is not None else 1


def graph_inputs(module: nn.Module, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """What the module's graph takes for a camera: rays [H*W, 3], or for a frame model its
    low-resolution rays [h, w, 3] (runtime.upsampling)."""
    factor = upsample_factor(module)
    return frame_rays(cam, factor) if factor > 1 else camera_rays(cam)


# --------------------------------------------------------------------------- metadata


def _as_scene(scene: SceneInfo | dict) -> SceneInfo:
    return scene if isinstance(scene, SceneInfo) else SceneInfo.from_dict(scene)


def student_metadata(student: nn.Module) -> dict[str, Any]:
    """Contract metadata of a train.student.Student (head, scene, model config, FLOPs)."""
    cfg = student.config.to_dict()
    meta = {
        "head": cfg["head"],
        "scene": student.scene.to_dict(),
        "model": {"type": "student", **cfg},
        "flops_per_ray": int(student.flops_per_ray()),
    }
    if upsample_factor(student) > 1:
        meta["upsample"] = {"factor": upsample_factor(student), "halo": HALO,
                            "channels": int(cfg["upsample_channels"])}
        meta["flops_per_pixel"] = float(student.flops_per_pixel())
    return meta


def module_metadata(module: nn.Module, head: str) -> dict[str, Any]:
    """Contract metadata of any module with ``config`` (dict or dataclass), ``scene`` and
    ``flops_per_ray()``, e.g. the NeRF teacher (head "nerf")."""
    cfg = module.config
    cfg = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)
    return {"head": head, "scene": _as_scene(module.scene).to_dict(), "model": cfg,
            "flops_per_ray": int(module.flops_per_ray())}


def _n_params(module: nn.Module) -> int:
    return int(sum(p.numel() for p in module.parameters()))


def _exporter_name(kind: str) -> str:
    return f"torch.onnx {kind} (torch {torch.__version__.split('+')[0]})"


def _full_metadata(meta: dict[str, Any], module: nn.Module, exporter: str, opset: int,
                   precision: str, parity: float) -> dict[str, Any]:
    for key in ("head", "scene", "model", "flops_per_ray"):
        if key not in meta:
            raise ExportError(f"export metadata lacks {key!r}")
    out = dict(meta)
    out["nerdf_format_version"] = contract.FORMAT_VERSION
    out["scene"] = _as_scene(meta["scene"]).to_dict()
    out["flops_per_ray"] = int(meta["flops_per_ray"])
    out["parity_max_abs"] = float(parity)
    out["exporter"] = exporter
    out["opset"] = int(opset)
    out["precision"] = precision
    out["params"] = _n_params(module)
    if out["head"] not in contract.HEADS:
        raise ExportError(f"export metadata head {out['head']!r} is not one of {contract.HEADS}")
    return out


def _set_metadata(model: onnx.ModelProto, meta: dict[str, Any]) -> None:
    del model.metadata_props[:]
    for key, value in contract.encode_metadata(meta).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value


# --------------------------------------------------------------------------- rays


def scene_camera(scene: SceneInfo) -> Camera:
    """The scene's default camera, or a plausible stand-in when the scene has none.

    Stand-ins: NDC scenes look down -z from the origin with the NDC training intrinsics; bounded
    scenes look at the origin from +z at the middle of [near, far].
    """
    cam = scene.default_camera
    if cam:
        c2w = cam.get("camera_to_world", np.eye(4).tolist())
        if all(k in cam for k in ("fx", "fy", "cx", "cy", "width", "height")):
            return Camera(c2w, cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"])
        from nerdf.runtime.poses import parse_camera_dict  # fov_y and other schema forms
        return parse_camera_dict({"camera_to_world": c2w, **cam})
    if scene.kind == "ndc":
        w, h, f = int(scene.ndc["width"]), int(scene.ndc["height"]), float(scene.ndc["focal"])
        return Camera(np.eye(4), f, f, w / 2, h / 2, w, h)
    c2w = np.eye(4)
    c2w[2, 3] = 0.5 * (scene.near + scene.far)
    return Camera.from_fov(c2w, 50.0, 128, 96)


def training_like_cameras(scene: SceneInfo, n: int = 8, seed: int = 0) -> list[Camera]:
    """Cameras spread like the training poses (scene.pose_distribution), default intrinsics.

    Orbit rigs: random azimuths (and elevations within the training spread) at the mean radius,
    looking at the centre. Forward rigs: the default camera's rotation at positions drawn from
    the training positions' principal axes and spread. Without usable statistics: the default
    camera alone.
    """
    from nerdf.runtime.cameras import look_at

    base = scene_camera(scene)
    dist = scene.pose_distribution or {}
    rng = np.random.default_rng(seed)
    cams = [base]
    try:
        if dist.get("rig") == "orbit":
            centre, up = np.asarray(dist["center"], float), np.asarray(dist["up"], float)
            ref = np.asarray(dist["azimuth_ref"], float)
            side = np.cross(up, ref)
            radius = float(dist["radius_mean"])
            for _ in range(n - 1):
                az = rng.uniform(0, 2 * np.pi)
                el = np.deg2rad(float(dist["elevation_mean_deg"])
                                + rng.uniform(-1, 1) * float(dist["elevation_edge_deg"]))
                eye = centre + radius * (np.cos(el) * (np.cos(az) * ref + np.sin(az) * side)
                                         + np.sin(el) * up)
                c2w = look_at(eye, centre, up)
                cams.append(Camera(c2w, base.fx, base.fy, base.cx, base.cy, base.width, base.height))
        elif dist.get("rig") == "forward":
            mu = np.asarray(dist["position_mean"], float)
            axes = np.asarray(dist["position_axes"], float)
            std = np.asarray(dist["position_std"], float)
            for _ in range(n - 1):
                c2w = base.c2w.copy()
                c2w[:3, 3] = mu + axes.T @ (std * rng.normal(size=3))
                cams.append(Camera(c2w, base.fx, base.fy, base.cx, base.cy, base.width, base.height))
    except (KeyError, TypeError, ValueError):  # statistics of another version: default only
        cams = [base]
    return cams


def parity_rays(scene: SceneInfo, n: int = PARITY_RAYS, seed: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Random rays near the training cameras: [n, 3] origins and directions, float32.

    Each ray takes one of training_like_cameras(scene) and a pixel uniform over its image widened
    by FRUSTUM_MARGIN on each side; its origin is jittered by ORIGIN_JITTER x a scene scale (NDC:
    the near plane distance; bounded: the camera's distance to the origin, else far).
    """
    rng = np.random.default_rng(seed)
    cams = training_like_cameras(scene, seed=seed)
    base = cams[0]
    if scene.kind == "ndc":
        scale = float(scene.ndc["near"])
    else:
        scale = float(np.linalg.norm(base.c2w[:3, 3])) or scene.far
    which = rng.integers(0, len(cams), n)
    u = rng.uniform(-FRUSTUM_MARGIN, 1 + FRUSTUM_MARGIN, n) * base.width
    v = rng.uniform(-FRUSTUM_MARGIN, 1 + FRUSTUM_MARGIN, n) * base.height
    o = np.empty((n, 3))
    d = np.empty((n, 3))
    for k, cam in enumerate(cams):
        sel = which == k
        o[sel], d[sel] = rays_for_pixels(cam, u[sel], v[sel])
    o = o + rng.normal(0.0, ORIGIN_JITTER * scale, o.shape)
    return o.astype(np.float32), d.astype(np.float32)


def _views(held_out: Any, module: nn.Module | None = None) -> list[dict]:
    """Normalise held-out input into views {name, rays_o, rays_d, shape, image}.

    Accepts None, a (rays_o, rays_d) pair of [M, 3] arrays/tensors, a list of Camera, or an
    object with ``.cameras`` (and optionally ``.images`` [V, H, W, 3]) such as distill.HeldOut.
    """
    if held_out is None:
        return []
    if isinstance(held_out, tuple) and len(held_out) == 2 and not isinstance(held_out[0], Camera):
        o, d = (np.asarray(x.detach().cpu() if torch.is_tensor(x) else x, np.float32) for x in held_out)
        if o.ndim != 2 or o.shape[1:] != (3,) or o.shape != d.shape:
            raise ExportError(f"held-out rays must be two [M, 3] arrays, got {o.shape} and {d.shape}")
        if module is not None and upsample_factor(module) > 1:
            raise ExportError("a frame model (upsample > 1) is checked on cameras, not on rays")
        return [{"name": "held-out rays", "rays_o": o, "rays_d": d, "shape": (o.shape[0],),
                 "image": None}]
    cameras = getattr(held_out, "cameras", held_out)
    images = getattr(held_out, "images", None)
    views = []
    for i, cam in enumerate(cameras):
        if not isinstance(cam, Camera):
            raise ExportError(f"held-out view {i} is not a Camera ({type(cam).__name__})")
        o, d = graph_inputs(module, cam) if module is not None else camera_rays(cam)
        image = None if images is None else np.asarray(images[i], np.float32)
        views.append({"name": cam.name or f"view {i}", "rays_o": o, "rays_d": d,
                      "shape": (cam.height, cam.width), "image": image})
    return views


# --------------------------------------------------------------------------- running


def cpu_session(model: str | Path | bytes, threads: int | None = None) -> ort.InferenceSession:
    src = str(model) if isinstance(model, (str, Path)) else model
    return ort.InferenceSession(src, session_options(threads), providers=["CPUExecutionProvider"])


def run_session(sess: ort.InferenceSession, o: np.ndarray, d: np.ndarray, chunk: int = EVAL_CHUNK
                ) -> dict[str, np.ndarray]:
    """rgb [M,3], depth [M], opacity [M] from an ORT session, chunked (runtime.model.run_rays);
    a frame model's low-resolution rays [h, w, 3] in one call (frames [fh, fw, ...])."""
    if o.ndim == 3:
        values = sess.run(list(contract.OUTPUTS), {"rays_o": np.ascontiguousarray(o, np.float32),
                                                   "rays_d": np.ascontiguousarray(d, np.float32)})
        return dict(zip(contract.OUTPUTS, values))
    return run_rays(sess, np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32),
                    chunk)


@torch.inference_mode()
def run_torch(module: nn.Module, o: np.ndarray, d: np.ndarray, chunk: int = EVAL_CHUNK
              ) -> dict[str, np.ndarray]:
    """The same three outputs from PyTorch eager, float32, chunked (frames in one call)."""
    if o.ndim == 3:
        outs = module(torch.from_numpy(np.ascontiguousarray(o)), torch.from_numpy(np.ascontiguousarray(d)))
        return {name: v.float().numpy() for name, v in zip(contract.OUTPUTS, outs)}
    parts = collections.defaultdict(list)
    for i in range(0, o.shape[0], chunk):
        rgb, depth, opacity = module(torch.from_numpy(o[i:i + chunk]), torch.from_numpy(d[i:i + chunk]))
        for name, value in zip(contract.OUTPUTS, (rgb, depth, opacity)):
            parts[name].append(value.float().numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}


def _errors(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """Max/mean |a - b| of rgb, max |a - b| of opacity, max relative error of depth."""
    for name in contract.OUTPUTS:
        if not np.all(np.isfinite(a[name])):
            return {"rgb_max_abs": math.inf, "rgb_mean_abs": math.inf, "nonfinite": name}
    rgb = np.abs(a["rgb"] - b["rgb"])
    depth_rel = np.abs(a["depth"] - b["depth"]) / np.maximum(np.abs(b["depth"]), 1e-6)
    return {
        "rgb_max_abs": float(rgb.max(initial=0.0)),
        "rgb_mean_abs": float(rgb.mean()) if rgb.size else 0.0,
        "opacity_max_abs": float(np.abs(a["opacity"] - b["opacity"]).max(initial=0.0)),
        "depth_max_rel": float(depth_rel.max(initial=0.0)),
    }


# --------------------------------------------------------------------------- graph inspection


def op_histogram(model: onnx.ModelProto) -> dict[str, int]:
    """{op_type: count} of the main graph, most frequent first."""
    counts = collections.Counter(node.op_type for node in model.graph.node)
    return dict(counts.most_common())


def graph_audit(model: onnx.ModelProto) -> dict[str, Any]:
    """Facts that point at needless work: float64 anywhere, shape-op and trig counts."""
    double = [init.name for init in model.graph.initializer if init.data_type == TensorProto.DOUBLE]
    for node in model.graph.node:
        for attr in node.attribute:
            if node.op_type == "Cast" and attr.name == "to" and attr.i == TensorProto.DOUBLE:
                double.append(node.name)
            if attr.name == "value" and attr.t.data_type == TensorProto.DOUBLE:
                double.append(node.name)
    hist = op_histogram(model)
    shape_ops = sum(hist.get(k, 0) for k in ("Shape", "Gather", "Unsqueeze", "Squeeze",
                                             "ConstantOfShape", "Expand", "Slice", "Reshape"))
    return {"nodes": len(model.graph.node), "float64": double, "shape_ops": shape_ops,
            "sin_cos": hist.get("Sin", 0) + hist.get("Cos", 0),
            "matmul_like": sum(hist.get(k, 0) for k in ("Gemm", "MatMul", "MatMulInteger",
                                                        "DynamicQuantizeMatMul"))}


def optimized_histogram(model_path: str | Path) -> dict[str, int]:
    """Op histogram of the graph onnxruntime actually runs (CPU, ORT_ENABLE_ALL)."""
    with tempfile.TemporaryDirectory() as tmp:
        opts = session_options()
        opts.optimized_model_filepath = os.path.join(tmp, "optimized.onnx")
        ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
        return op_histogram(onnx.load(opts.optimized_model_filepath))


# --------------------------------------------------------------------------- export


def _torchscript_export(wrapped: nn.Module, o: torch.Tensor, d: torch.Tensor, opset: int,
                        frame: bool = False) -> bytes:
    buf = io.BytesIO()
    axes = {name: {0: "N"} for name in (*contract.INPUTS, *contract.OUTPUTS)}
    if frame:  # rays [h, w, 3] -> frames [H, W, ...]
        axes = {**{n: {0: "h", 1: "w"} for n in contract.INPUTS},
                **{n: {0: "H", 1: "W"} for n in contract.OUTPUTS}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy-exporter deprecation notice and tracer hints
        torch.onnx.export(wrapped, (o, d), buf, dynamo=False, opset_version=opset,
                          input_names=list(contract.INPUTS), output_names=list(contract.OUTPUTS),
                          dynamic_axes=axes, do_constant_folding=True)
    return buf.getvalue()


def _dynamo_export(wrapped: nn.Module, o: torch.Tensor, d: torch.Tensor, opset: int,
                   frame: bool = False) -> bytes:
    n = torch.export.Dim("N", min=1)
    shapes = ({0: n}, {0: n})
    if frame:
        h, w = torch.export.Dim("h", min=2), torch.export.Dim("w", min=2)
        shapes = ({0: h, 1: w}, {0: h, 1: w})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(wrapped, (o, d), dynamo=True, opset_version=opset,
                                    input_names=list(contract.INPUTS),
                                    output_names=list(contract.OUTPUTS),
                                    dynamic_shapes=shapes, optimize=True, verbose=False)
    return program.model_proto.SerializeToString()


# Which of torch's exporters runs first ("torchscript": then dynamo if tracing fails; "dynamo":
# dynamo only). TorchScript stays the default for now: on the same students the dynamo exporter
# gives the same parity (3e-7) but takes 12-13 s an export against 0.6-0.8 s (BENCHMARKS.md,
# issue 14), which the test suite's ~60 exports cannot afford.
EXPORTERS = {"torchscript": (("TorchScript", _torchscript_export), ("dynamo", _dynamo_export)),
             "dynamo": (("dynamo", _dynamo_export),)}


def trace_to_onnx(module: nn.Module, scene: SceneInfo, opset: int = 17,
                  exporter: str = "torchscript") -> tuple[onnx.ModelProto, str]:
    """The module's three outputs as a checked ONNX model (no metadata yet) and the exporter used.

    ``exporter`` (EXPORTERS): "torchscript" tries the TorchScript exporter first (predictable
    graphs, fast) with dynamo as the fall-back when tracing fails; "dynamo" uses the exporter
    torch maintains (torch.onnx.export(dynamo=True)) alone.
    """
    if exporter not in EXPORTERS:
        raise ExportError(f"exporter must be one of {', '.join(EXPORTERS)}, got {exporter!r}")
    wrapped = GraphOutputs(module).eval()
    factor = upsample_factor(module)
    if factor > 1:
        cam = scene_camera(scene)
        cam = cam.resized(9 * factor, 7 * factor)
        o, d = (torch.from_numpy(x) for x in frame_rays(cam, factor))
    else:
        o, d = (torch.from_numpy(x) for x in parity_rays(scene, TRACE_RAYS, seed=1))
    errors = []
    for kind, fn in EXPORTERS[exporter]:
        try:
            with torch.no_grad():
                model = onnx.load_from_string(fn(wrapped, o, d, opset, frame=factor > 1))
            onnx.checker.check_model(model, full_check=True)
            return model, _exporter_name(kind)
        except Exception as err:  # exporter internals raise many types; keep the first line
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            errors.append(f"{kind}: {first[:300]}")
    raise ExportError("torch.onnx could not export the module (" + "; ".join(errors) + ")")


def rewrite_softplus(model: onnx.ModelProto) -> int:
    """Replace each Softplus node by relu(x) + log(1 + exp(-|x|)), in place; returns the count.

    onnxruntime's CPU Softplus kernel is scalar: profiled at ~17 ms per 8192 rays for the
    [R, 64] density samples of the D=8 student, against ~3 ms for these six vectorised
    element-wise ops. The identity is exact; in float32 it differs from softplus by < 1.2e-7
    absolute (log(1 + e) rounds for e < 6e-8), and the parity check covers it.
    """
    nodes, count = [], 0
    for node in model.graph.node:
        if node.op_type != "Softplus":
            nodes.append(node)
            continue
        x, y = node.input[0], node.output[0]
        p = f"nerdf_softplus_{count}"
        one = numpy_helper.from_array(np.array(1.0, np.float32), f"{p}_one")
        model.graph.initializer.append(one)
        make = onnx.helper.make_node
        nodes += [make("Abs", [x], [f"{p}_abs"], name=f"{p}_abs"),
                  make("Neg", [f"{p}_abs"], [f"{p}_neg"], name=f"{p}_neg"),
                  make("Exp", [f"{p}_neg"], [f"{p}_exp"], name=f"{p}_exp"),
                  make("Add", [f"{p}_exp", one.name], [f"{p}_1p"], name=f"{p}_1p"),
                  make("Log", [f"{p}_1p"], [f"{p}_log"], name=f"{p}_log"),
                  make("Relu", [x], [f"{p}_relu"], name=f"{p}_relu"),
                  make("Add", [f"{p}_relu", f"{p}_log"], [y], name=f"{p}_sum")]
        count += 1
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    return count


GRAPH_PASSES = {"softplus_as_exp_log": rewrite_softplus}


def optimize_graph(model: onnx.ModelProto) -> list[str]:
    """Apply GRAPH_PASSES in place (exact rewrites; parity is checked afterwards).
    Returns the names of the passes that changed something."""
    applied = [name for name, fn in GRAPH_PASSES.items() if fn(model)]
    onnx.checker.check_model(model)
    return applied


def _tmp_path(target: Path) -> Path:
    """The temp file the model is written to before parity passes (runtime.files.temp_beside);
    the rename over ``target`` happens only after it does."""
    return Path(temp_beside(target, suffix=".tmp.onnx"))


def _save(model: onnx.ModelProto, path: Path) -> None:
    with open(path, "wb") as fh:
        fh.write(model.SerializeToString())
        fh.flush()
        os.fsync(fh.fileno())


def int8_path_for(out_path: str | Path) -> Path:
    """scene.onnx -> scene.int8.onnx (beside it)."""
    p = Path(out_path)
    stem = p.name[:-5] if p.name.endswith(".onnx") else p.name
    return p.with_name(f"{stem}.int8.onnx")


def gemm_to_matmul(model: onnx.ModelProto) -> list[str]:
    """Rewrite Gemm(A, W, b) with constant W into MatMul(A, W') + Add(b), in place.

    onnxruntime's dynamic quantiser handles MatMul but not Gemm, and the TorchScript exporter
    writes nn.Linear on 2-D inputs as Gemm. A Gemm with transA (the first MLP layer, fed the
    channel-major encoding) gets an explicit Transpose of A first. Returns the names of the new
    MatMul nodes (the MLP layers), so only they are quantised and the Fourier decode stays in
    float.
    """
    inits = {init.name: init for init in model.graph.initializer}
    new_nodes, matmuls = [], []
    for node in model.graph.node:
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        ok = (node.op_type == "Gemm" and node.input[1] in inits and attrs.get("alpha", 1.0) == 1.0
              and attrs.get("beta", 1.0) == 1.0)
        if not ok:
            new_nodes.append(node)
            continue
        weight = numpy_helper.to_array(inits[node.input[1]])
        if attrs.get("transB", 0):
            weight = weight.T
        name = f"{_QUANT_PREFIX}{len(matmuls)}"
        w_init = numpy_helper.from_array(np.ascontiguousarray(weight), f"{name}_weight")
        model.graph.initializer.append(w_init)
        has_bias = len(node.input) > 2 and node.input[2]
        mm_out = f"{name}_out" if has_bias else node.output[0]
        a = node.input[0]
        if attrs.get("transA", 0):
            new_nodes.append(onnx.helper.make_node("Transpose", [a], [f"{name}_a"], perm=[1, 0],
                                                   name=f"{name}_transpose"))
            a = f"{name}_a"
        new_nodes.append(onnx.helper.make_node("MatMul", [a, w_init.name], [mm_out], name=name))
        if has_bias:
            new_nodes.append(onnx.helper.make_node("Add", [mm_out, node.input[2]],
                                                   [node.output[0]], name=f"{name}_bias"))
        matmuls.append(name)
    del model.graph.node[:]
    model.graph.node.extend(new_nodes)
    # Drop initializers nothing reads any more (the transposed Gemm weights).
    used = {i for n in model.graph.node for i in n.input}
    keep = [init for init in model.graph.initializer if init.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return matmuls


def quantize_int8(fp32_model: onnx.ModelProto, out_path: Path, per_channel: bool,
                  skip_first: bool = False) -> None:
    """Dynamic 8-bit quantisation of the MLP weights (MatMul only) written to ``out_path``.

    Signed weights in the reduced 7-bit range (QInt8, reduce_range): onnxruntime then runs its
    u8 x s8 kernels, whose pairwise int16 sums cannot saturate (255 * 64 * 2 < 32768). Full 8-bit
    signed weights saturate on x86 CPUs without VNNI (AVX2/AVX-512 only); measured on such a
    Xeon: rgb error 0.23 max / 0.031 mean, against 0.021 / 0.003 with the reduced range. Unsigned
    weights (u8 x u8) are as accurate but ran at 0.87x the float32 graph there, the reduced
    range at 1.18x. The machine that runs the file is unknown at export time, so the export takes
    the kernel that is exact everywhere.
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.ModelProto()
    model.CopyFrom(fp32_model)
    del model.metadata_props[:]
    names = gemm_to_matmul(model)
    if skip_first:
        names = names[1:]
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the quantiser logs a "consider pre-processing" hint each call
    try:
        quantize_dynamic(model, str(out_path), op_types_to_quantize=["MatMul"],
                         per_channel=per_channel, weight_type=QuantType.QInt8, reduce_range=True,
                         nodes_to_quantize=names)
    finally:
        root.setLevel(level)


def _timed(fn, repeats: int) -> float:
    return best_of(fn, repeats)  # one warm-up: allocations, arena growth, oneDNN/MLAS packing


def benchmark(model_paths: dict[str, Path], module: nn.Module | None, scene: SceneInfo,
              size: tuple[int, int] = BENCH_SIZE, repeats: int = 3, threads: int | None = None,
              chunk: int = EVAL_CHUNK) -> dict[str, float]:
    """Frames per second for one ``size`` frame of the default camera: each ORT model (CPU,
    ORT_ENABLE_ALL) and PyTorch eager, interleaved in one run so they share the machine's load.
    Best of ``repeats``."""
    cam = scene_camera(scene).resized(*size)
    o, d = graph_inputs(module, cam) if module is not None else camera_rays(cam)
    runners = {name: (lambda s=cpu_session(p, threads): run_session(s, o, d, chunk))
               for name, p in model_paths.items()}
    if module is not None:
        wrapped = GraphOutputs(module).eval()
        runners["torch_eager"] = lambda: run_torch(wrapped, o, d, chunk)
    best = {name: math.inf for name in runners}
    for _ in range(repeats):
        for name, fn in runners.items():
            best[name] = min(best[name], _timed(fn, 1))
    out = {f"fps_{name}": 1.0 / t for name, t in best.items()}
    if module is not None:
        for name in model_paths:
            out[f"speedup_{name}_vs_torch"] = best["torch_eager"] / best[name]
    out["frame"] = f"{size[0]}x{size[1]}"
    out["torch_threads"] = torch.get_num_threads()
    return out


def export_module(module: nn.Module, meta: dict[str, Any], out_path: str | Path, opset: int = 17,
                  int8: bool = False, held_out_rays: Any = None, *, int8_path: str | Path | None = None,
                  n_parity_rays: int = PARITY_RAYS, bench: bool = True, seed: int = 0,
                  tolerance: float = PARITY_TOL, optimize: bool = True,
                  exporter: str = "torchscript", precision: str = "fp32",
                  tables: str = "fp32") -> dict[str, Any]:
    """Export any module with forward(rays_o, rays_d) -> dict(rgb, depth, opacity) to ONNX.

    Args:
        module: float32 torch module (eval mode is set here); e.g. a Student or a NeRF teacher.
        meta: contract metadata: "head", "scene" (SceneInfo or dict), "model" (config dict),
            "flops_per_ray"; extra JSON-able keys are stored too. The exporter adds
            nerdf_format_version, parity_max_abs, exporter, opset, precision, params.
        out_path: the fp32 model file (written atomically, only after parity passes).
        int8: also write a dynamically quantised copy to ``int8_path`` (default scene.int8.onnx).
        held_out_rays: None, a (rays_o [M,3], rays_d [M,3]) pair, a list of Camera, or an object
            with .cameras and .images (HeldOut): checked for parity and used for the int8 report.
        optimize: apply the exact graph rewrites of GRAPH_PASSES (recorded as "graph_passes").
        bench: measure frames per second at BENCH_SIZE (ORT fp32 / int8 vs PyTorch eager).
        exporter: which torch exporter (trace_to_onnx); the parity check is the same for both.
        precision: what ``out_path`` holds: "fp32", "int8" (the dynamically quantised graph),
            "auto" (choose_precision: int8 where it is faster on this CPU and within
            PRECISION_LOSS_DB; the measurement is kept in the metadata as "precision_choice"),
            or "fp16" (for GPU providers; parity within PARITY_TOL_FP16).
        tables: how feature tables (Gather sources, a ``--grid vm`` student's) are stored:
            "fp32", "fp16", "int8" (export/tables.py), or "auto": the most compact whose PSNR
            loss is at most TABLE_LOSS_DB (``choose_tables``; recorded as "tables").
    Returns:
        report dict: path, size_mb, parity (errors on random / held-out rays), int8 (errors, PSNR
        loss, path), ops (op histogram), ops_optimized, audit, flops_per_ray, params, fps.
    Raises:
        ExportError when the export fails or the fp32 rgb parity exceeds ``tolerance``; no file
        is left behind in that case.
    """
    out_path = Path(out_path)
    if precision not in PRECISIONS:
        raise ExportError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if tables not in TABLE_FORMATS:
        raise ExportError(f"tables must be one of {', '.join(TABLE_FORMATS)}, got {tables!r}")
    if tables != "fp32" and precision == "fp16":
        raise ExportError("--tables applies to fp32 and int8 graphs; an fp16 graph stores its "
                          "tables in fp16 already")
    scene = _as_scene(meta["scene"])
    module = module.float().eval()
    if not out_path.parent.is_dir():
        raise ExportError(f"{out_path}: output folder {out_path.parent} does not exist")
    start = time.perf_counter()
    model, exporter = trace_to_onnx(module, scene, opset, exporter)
    passes = optimize_graph(model) if optimize else []
    if passes:
        meta = {**meta, "graph_passes": passes}
    wrapped = GraphOutputs(module).eval()

    tmp_files: list[Path] = []
    try:
        tmp = _tmp_path(out_path)
        tmp_files.append(tmp)
        _set_metadata(model, _full_metadata(meta, module, exporter, opset, "fp32", math.nan))
        _save(model, tmp)
        sess = cpu_session(tmp)

        if upsample_factor(module) > 1:  # frames of cameras spread like the training poses
            f = upsample_factor(module)
            sets = [{"name": f"random frame {i}", "image": None,
                     **dict(zip(("rays_o", "rays_d"), frame_rays(cam.resized(12 * f, 9 * f), f)))}
                    for i, cam in enumerate(training_like_cameras(scene, n=4, seed=seed))]
        else:
            o, d = parity_rays(scene, n_parity_rays, seed)
            sets = [{"name": "random", "rays_o": o, "rays_d": d, "shape": (o.shape[0],),
                     "image": None}]
        sets += _views(held_out_rays, module)
        parity: dict[str, Any] = {}
        renders = []
        for view in sets:
            ref = run_torch(wrapped, view["rays_o"], view["rays_d"])
            got = run_session(sess, view["rays_o"], view["rays_d"])
            renders.append((view, ref, got))
            err = _errors(got, ref)
            key = "random" if view["name"].startswith("random") else "held_out"
            prev = parity.get(key)
            if prev is None or err["rgb_max_abs"] > prev["rgb_max_abs"]:
                parity[key] = {**err, "rays": int(np.prod(view["rays_o"].shape[:-1]))}
        worst = max(p["rgb_max_abs"] for p in parity.values())
        if not worst <= tolerance:
            raise ExportError(f"{out_path}: ONNX/PyTorch rgb parity {worst:.3g} exceeds "
                              f"{tolerance:g} ({parity}); nothing written")

        # The final file carries its own measured parity (of the fp32 graph, before any
        # compact tables: their cost is measured as a PSNR loss instead).
        _set_metadata(model, _full_metadata(meta, module, exporter, opset, "fp32", worst))
        table_report = None
        if tables != "fp32" and table_initializers(model):
            model, table_report = choose_tables(model, tables, renders, tmp)
            _set_metadata(model, {**_metadata_dict(model), "tables": table_report})
        _save(model, tmp)
        report: dict[str, Any] = {
            "path": str(out_path), "exporter": exporter, "opset": opset,
            "head": meta["head"], "flops_per_ray": int(meta["flops_per_ray"]), "graph_passes": passes,
            "params": _n_params(module), "parity": parity, "parity_max_abs": worst,
            "parity_tolerance": tolerance, "ops": op_histogram(model), "audit": graph_audit(model),
            "ops_optimized": optimized_histogram(tmp),
        }
        if table_report is not None:
            report["tables"] = table_report

        final_int8 = None
        tmp8 = None
        if int8 or precision in ("int8", "auto"):
            final_int8 = Path(int8_path) if int8_path else int8_path_for(out_path)
            report["int8"], tmp8 = _export_int8(model, meta, module, exporter, opset, final_int8,
                                                renders)
            tmp_files.append(tmp8)
            if not int8:
                final_int8 = None  # only measured for the choice, not written beside
                report["int8"].update(path=None, size_mb=None)

        if bench:
            paths = {"ort_fp32": tmp}
            if tmp8 is not None:
                paths["ort_int8"] = tmp8
            report["fps"] = benchmark(paths, module, scene)

        report["precision"] = precision if precision in ("fp32", "fp16") else None
        if precision == "fp16":
            report["fp16"] = _convert_fp16(model, meta, module, exporter, opset, tmp, renders)
        elif precision != "fp32":
            choice = (choose_precision(tmp, tmp8, report["int8"], scene, module=module)
                      if precision == "auto"
                      else {"chosen": "int8", "rule": "asked for (--precision int8)"})
            report["precision_choice"] = choice
            report["precision"] = choice["chosen"]
            # What ships is always written at tmp (renamed to out_path below), with the choice
            # in its metadata; an int8 copy asked for with --int8 stays beside as it is.
            shipped = onnx.load(str(tmp8 if choice["chosen"] == "int8" else tmp))
            _set_metadata(shipped, {**_metadata_dict(shipped), "precision_choice": choice})
            _save(shipped, tmp)

        os.replace(tmp, out_path)
        report["size_mb"] = out_path.stat().st_size / 1e6
        if final_int8 is not None:
            os.replace(tmp_files[-1], final_int8)
            report["int8"]["size_mb"] = final_int8.stat().st_size / 1e6
        report["seconds"] = time.perf_counter() - start
        return report
    finally:
        for p in tmp_files:
            p.unlink(missing_ok=True)


def _psnr_loss(renders: list, outs: list[dict]) -> tuple[float | None, float | None]:
    """(mean PSNR loss against the images of the views that have one, mean PSNR against the
    fp32 renders of those that do not) of ``outs``, one per ``renders`` entry; None if none."""
    loss, vs_fp32 = [], []
    for (view, _, fp32), out in zip(renders, outs):
        if view["image"] is not None:
            img = view["image"]
            loss.append(psnr(_as_image(fp32["rgb"], img.shape), img)
                        - psnr(_as_image(out["rgb"], img.shape), img))
        else:
            vs_fp32.append(psnr(out["rgb"], fp32["rgb"]))
    return (float(np.mean(loss)) if loss else None,
            float(np.mean(vs_fp32)) if vs_fp32 else None)


def choose_tables(model: onnx.ModelProto, tables: str, renders: list, tmp: Path
                  ) -> tuple[onnx.ModelProto, dict]:
    """Store the feature tables of ``model`` as asked ("fp16" / "int8"), or for "auto" as the most
    compact format that costs at most TABLE_LOSS_DB: against the held-out images where the views
    have them, else by matching the fp32 renders to TABLE_VS_FP32_DB. Each candidate is scored on
    the parity views through a real onnxruntime session. Returns (model to ship, report)."""
    candidates = ("int8", "fp16") if tables == "auto" else (tables,)
    tried = {}
    for fmt in candidates:
        small, sizes = compress_tables(model, fmt)
        probe = tmp.with_name(tmp.name + f".{fmt}")
        try:
            _save(small, probe)
            sess = cpu_session(probe)
            outs = [run_session(sess, v["rays_o"], v["rays_d"]) for v, _, _ in renders]
        finally:
            probe.unlink(missing_ok=True)
        loss, vs_fp32 = _psnr_loss(renders, outs)
        ok = (loss <= TABLE_LOSS_DB) if loss is not None else (vs_fp32 >= TABLE_VS_FP32_DB)
        tried[fmt] = {"psnr_loss_db": loss, "psnr_vs_fp32_db": vs_fp32, "within": bool(ok),
                      **sizes}
        if tables != "auto" or ok:
            rule = ("asked for (--tables)" if tables != "auto" else
                    f"most compact within {TABLE_LOSS_DB} dB")
            return small, {"format": fmt, "rule": rule, "tried": tried}
    return model, {"format": "fp32", "rule": f"no compact format within {TABLE_LOSS_DB} dB",
                   "tried": tried}


def _metadata_dict(model: onnx.ModelProto) -> dict[str, Any]:
    """metadata_props as JSON values (what _set_metadata wrote)."""
    return {p.key: json.loads(p.value) for p in model.metadata_props}


def time_rays(paths: dict[str, Path], scene: SceneInfo, n_rays: int = PRECISION_TIMING_RAYS,
              repeats: int = 5, threads: int | None = None, module: nn.Module | None = None
              ) -> dict[str, float]:
    """Microseconds per network evaluation of each model file on the same camera rays,
    interleaved (each round times every file once, so they share the machine's load), best of
    ``repeats``. A frame model (``module`` with an upsampler) runs one low-resolution frame."""
    side = int(math.ceil(math.sqrt(n_rays)))
    factor = upsample_factor(module) if module is not None else 1
    if factor > 1:
        o, d = frame_rays(scene_camera(scene).resized(side * factor, side * factor), factor)
        n_rays = side * side
    else:
        o, d = camera_rays(scene_camera(scene).resized(side, side))
        o, d = o[:n_rays], d[:n_rays]
    threads = threads or cpu.physical_cores()
    sessions = {name: cpu_session(p, threads) for name, p in paths.items()}
    best = {name: math.inf for name in sessions}
    for name, sess in sessions.items():  # warm-up: arena growth, weight packing
        run_session(sess, o, d)
    for _ in range(repeats):
        for name, sess in sessions.items():
            best[name] = min(best[name], best_of(lambda s=sess: run_session(s, o, d), 1,
                                                 warmup=0))
    return {name: t * 1e6 / n_rays for name, t in best.items()}


def choose_precision(fp32_path: Path, int8_path: Path, int8_report: dict, scene: SceneInfo,
                     threads: int | None = None, module: nn.Module | None = None) -> dict[str, Any]:
    """The precision to ship, measured on this machine: int8 when it renders faster than fp32
    here and costs at most PRECISION_LOSS_DB (against the held-out images when there are any,
    otherwise PSNR(int8 vs fp32) >= PRECISION_VS_FP32_DB). Returns the record kept in the model's
    metadata: the choice, the timings, the loss and this CPU's model and flags."""
    threads = threads or cpu.physical_cores()
    timing = time_rays({"fp32": fp32_path, "int8": int8_path}, scene, threads=threads,
                       module=module)
    speedup = timing["fp32"] / timing["int8"]
    loss, vs_fp32 = int8_report.get("psnr_loss_db"), int8_report.get("psnr_vs_fp32_db")
    if loss is not None:
        accurate = loss <= PRECISION_LOSS_DB
        rule = f"int8 if faster and PSNR loss vs images <= {PRECISION_LOSS_DB} dB"
    else:
        accurate = vs_fp32 is not None and vs_fp32 >= PRECISION_VS_FP32_DB
        rule = f"int8 if faster and PSNR vs fp32 >= {PRECISION_VS_FP32_DB} dB (no images)"
    chosen = "int8" if accurate and speedup > 1.05 else "fp32"
    return {"chosen": chosen, "rule": rule, "int8_speedup": speedup,
            "us_per_ray": timing, "psnr_loss_db": loss, "psnr_vs_fp32_db": vs_fp32,
            "threads": threads, "rays": PRECISION_TIMING_RAYS, **cpu.describe()}


def _convert_fp16(model: onnx.ModelProto, meta: dict, module: nn.Module, exporter: str,
                  opset: int, path: Path, renders: list) -> dict:
    """Rewrite ``path`` as the fp16 graph (float32 inputs and outputs) once it matches PyTorch
    float32 within PARITY_TOL_FP16 on the parity rays and views; ExportError otherwise."""
    from onnxruntime.transformers.float16 import convert_float_to_float16

    half = convert_float_to_float16(model, keep_io_types=True, disable_shape_infer=False)
    half = onnx.load_from_string(half.SerializeToString())
    del half.metadata_props[:]
    _save(half, path)
    sess = cpu_session(path)
    worst = 0.0
    for view, ref, _ in renders:
        err = _errors(run_session(sess, view["rays_o"], view["rays_d"]), ref)
        worst = max(worst, err["rgb_max_abs"])
    if not worst <= PARITY_TOL_FP16:
        raise ExportError(f"{path}: the fp16 graph's rgb differs from PyTorch by {worst:.3g} "
                          f"(> {PARITY_TOL_FP16:g}); nothing written")
    _set_metadata(half, _full_metadata(meta, module, exporter, opset, "fp16", worst))
    _save(half, path)
    return {"parity_max_abs": worst, "parity_tolerance": PARITY_TOL_FP16}


def _as_image(rgb: np.ndarray, shape: tuple) -> np.ndarray:
    """Rendered rgb as an image of ``shape``: rays [H*W, 3] reshaped, a frame [>=H, >=W, 3] cropped."""
    if rgb.ndim == 3:
        return rgb[:shape[0], :shape[1]]
    return rgb.reshape(shape)


def _export_int8(model: onnx.ModelProto, meta: dict, module: nn.Module, exporter: str, opset: int,
                 final: Path, renders: list) -> tuple[dict, Path]:
    """Quantise (per-tensor and per-channel; keep the more accurate one) and score against fp32.

    PSNR loss, when the held-out views carry images: mean over views of
    PSNR(fp32, image) - PSNR(int8, image) (positive = int8 is worse). Without images: the mean
    PSNR of int8 renders against fp32 renders (random rays count as one "view").
    """
    if not final.parent.is_dir():
        raise ExportError(f"{final}: output folder {final.parent} does not exist")
    candidates = {}
    try:
        for per_channel in (False, True):
            tmp8 = _tmp_path(final)
            candidates[per_channel] = {"path": tmp8}
            quantize_int8(model, tmp8, per_channel)
            sess8 = cpu_session(tmp8)
            outs = [run_session(sess8, v["rays_o"], v["rays_d"]) for v, _, _ in renders]
            errs = [_errors(o8, got) for o8, (_, _, got) in zip(outs, renders)]
            candidates[per_channel].update(
                outs=outs, errs=errs, mean=float(np.mean([e["rgb_mean_abs"] for e in errs])))
        best_pc = min(candidates, key=lambda k: candidates[k]["mean"])
    except BaseException:
        for c in candidates.values():
            c["path"].unlink(missing_ok=True)
        raise
    for pc, c in candidates.items():
        if pc != best_pc:
            c["path"].unlink(missing_ok=True)
    best = candidates[best_pc]
    tmp8 = best["path"]
    worst = max(e["rgb_max_abs"] for e in best["errs"])
    if not math.isfinite(worst):
        tmp8.unlink(missing_ok=True)
        raise ExportError(f"{final}: the int8 model gives non-finite outputs")

    loss, vs_fp32 = _psnr_loss(renders, best["outs"])
    report = {
        "path": str(final), "per_channel": best_pc,
        "rgb_max_abs": worst, "rgb_mean_abs": best["mean"],
        "per_tensor_mean_abs": candidates[False]["mean"],
        "per_channel_mean_abs": candidates[True]["mean"],
        "psnr_loss_db": loss, "psnr_vs_fp32_db": vs_fp32,
    }
    int8_model = onnx.load(str(tmp8))
    _set_metadata(int8_model, {**_full_metadata(meta, module, exporter, opset, "int8", worst),
                               "quantization": {"method": "onnxruntime quantize_dynamic",
                                                "weights": "int8 (7-bit range)", "ops": ["MatMul"],
                                                "per_channel": best_pc}})
    _save(int8_model, tmp8)
    report["ops"] = op_histogram(int8_model)
    return report, tmp8


def export_student(student: nn.Module, out_path: str | Path, opset: int = 17, int8: bool = False,
                   held_out_rays: Any = None, **kwargs) -> dict[str, Any]:
    """Export a train.student.Student (fourier or rgb head) with its contract metadata.

    See export_module for the arguments and the report; ``extra_meta`` (a dict of JSON-able
    values) adds keys to the metadata.
    """
    meta = {**student_metadata(student), **kwargs.pop("extra_meta", {})}
    return export_module(student, meta, out_path, opset, int8, held_out_rays, **kwargs)


def export_teacher(teacher: nn.Module, out_path: str | Path, opset: int = 17, int8: bool = False,
                   held_out_rays: Any = None, **kwargs) -> dict[str, Any]:
    """Export a NeRF-MLP teacher (train.nerf_teacher.NerfTeacher) with head "nerf"."""
    meta = {**module_metadata(teacher, "nerf"), **kwargs.pop("extra_meta", {})}
    return export_module(teacher, meta, out_path, opset, int8, held_out_rays, **kwargs)
