"""Where an exported frame's time goes: encoding, MLP and rendering shares from onnxruntime's
profiler, the MLP's achieved GFLOP/s against a fp32 GEMM ceiling measured in the same run, and the
same model in PyTorch eager timed the same way.

    stage_breakdown(scene.onnx, student, rays_o, rays_d, threads=2)
        -> {"stages": {encoding, mlp, rendering, other: {"ms", "share"}}, "mlp_gflops", "ceiling",
            "mlp_vs_gemm_ceiling", "ort_seconds", "torch_eager_seconds", "onnx_vs_torch_eager", ...}

How nodes are assigned to stages (``classify_nodes``), on the graph onnxruntime actually runs (the
session's optimised graph, saved by the profiling session itself so node names match the trace):

1. MLP entry: a matrix-multiply node (MatMul, Gemm, FusedGemm, FusedMatMul, or the int8 forms
   DynamicQuantizeMatMul, DynamicQuantizeLinear, MatMulInteger, MatMulIntegerToFloat) whose first
   input is the output of a Concat: the encoding's concatenation feeds the first layer. If no
   such node exists, the first matrix-multiply node with a constant 2-D weight.
2. MLP: the entry and every node reachable from it through MLP op types only (the
   matrix-multiply ops above, Add, Relu, Mul, Cast, Identity): the hidden layers with their bias,
   residual adds and activations. The closure stops at the first other op (the Reshape of the
   Fourier coefficients, or the rgb head's Sigmoid), i.e. just after the last MLP layer.
3. Encoding: every other node that is an ancestor of an MLP entry (ray-space transform, positional
   encoding, spherical harmonics, the Concat).
4. Rendering: every remaining node (Fourier decode, activations, compositing, depth); "other":
   profiled kernels whose name is not in the saved graph (none are expected on the CPU provider).

Shares are of the summed kernel time of the profiled frame(s); ``kernel_vs_wall`` says how much of
the frame's wall time (onnxruntime's own ``model_run`` events) the kernels cover. The rule is
written for the students' one-MLP graphs; on a NeRF teacher (two MLPs with sampling between them)
the coarse pass's compositing counts as the fine pass's encoding.
"""

from __future__ import annotations

import collections
import ctypes
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from nerdf.runtime.model import session_options
from nerdf.runtime.timing import best_of, interleaved_best_of

MATMUL_OPS = frozenset({"MatMul", "Gemm", "FusedGemm", "FusedMatMul", "DynamicQuantizeMatMul",
                        "DynamicQuantizeLinear", "MatMulInteger", "MatMulIntegerToFloat",
                        "QGemm", "QLinearMatMul"})
MLP_OPS = MATMUL_OPS | {"Add", "Relu", "Mul", "Cast", "Identity"}
STAGES = ("encoding", "mlp", "rendering", "other")
GEMM_ROWS = 65536


# --------------------------------------------------------------------------- graph


def _initializer_shapes(model: onnx.ModelProto) -> dict[str, tuple[int, ...]]:
    return {init.name: tuple(int(d) for d in init.dims) for init in model.graph.initializer}


def classify_nodes(model: onnx.ModelProto) -> dict[str, str]:
    """Stage ("encoding" | "mlp" | "rendering") of each named node of ``model``'s main graph.

    See the module docstring for the rule. Raises ValueError when the graph has no
    matrix-multiply node at all (nothing to call an MLP).
    """
    nodes = list(model.graph.node)
    inits = _initializer_shapes(model)
    producer = {out: i for i, n in enumerate(nodes) for out in n.output}
    consumers: dict[str, list[int]] = collections.defaultdict(list)
    for i, n in enumerate(nodes):
        for name in n.input:
            consumers[name].append(i)

    def has_weight(n) -> bool:
        return any(len(inits.get(x, ())) == 2 for x in list(n.input)[:2])

    entries = [i for i, n in enumerate(nodes) if n.op_type in MATMUL_OPS and n.input
               and n.input[0] in producer and nodes[producer[n.input[0]]].op_type == "Concat"]
    if not entries:
        entries = [i for i, n in enumerate(nodes) if n.op_type in MATMUL_OPS and has_weight(n)][:1]
    if not entries:
        raise ValueError(f"graph {model.graph.name!r}: no MatMul/Gemm node, cannot find the MLP")

    mlp: set[int] = set()
    stack = list(entries)
    while stack:
        i = stack.pop()
        if i in mlp:
            continue
        mlp.add(i)
        for out in nodes[i].output:
            stack.extend(j for j in consumers.get(out, []) if nodes[j].op_type in MLP_OPS)

    encoding: set[int] = set()
    stack = [producer[x] for i in entries for x in nodes[i].input if x in producer]
    while stack:
        i = stack.pop()
        if i in encoding or i in mlp:
            continue
        encoding.add(i)
        stack.extend(producer[x] for x in nodes[i].input if x in producer)

    stage = {}
    for i, n in enumerate(nodes):
        stage[n.name] = "mlp" if i in mlp else "encoding" if i in encoding else "rendering"
    return stage


def mlp_flops_per_row(model: onnx.ModelProto, stages: dict[str, str]) -> int:
    """2 x multiply-adds per input row of the MLP's matrix multiplies (from their 2-D constant
    weights), i.e. FLOPs per ray for the students."""
    inits = _initializer_shapes(model)
    total = 0
    for n in model.graph.node:
        if stages.get(n.name) != "mlp" or n.op_type not in MATMUL_OPS:
            continue
        for x in list(n.input)[:2]:
            shape = inits.get(x, ())
            if len(shape) == 2:
                total += 2 * shape[0] * shape[1]
                break
    return int(total)


# --------------------------------------------------------------------------- timing helpers


def run_chunks(sess: ort.InferenceSession, o: np.ndarray, d: np.ndarray, chunk: int) -> None:
    """Run all rays through a nerdf session, ``chunk`` rays per call (outputs discarded)."""
    for i in range(0, o.shape[0], chunk):
        sess.run(None, {"rays_o": o[i:i + chunk], "rays_d": d[i:i + chunk]})


# --------------------------------------------------------------------------- the profiler


def _trace_events(path: str) -> list[dict]:
    with open(path) as fh:
        data = json.load(fh)
    return data if isinstance(data, list) else data.get("traceEvents", [])


def profile_model(model_path: str | Path, rays_o: np.ndarray, rays_d: np.ndarray,
                  threads: int | None = None, chunk: int = 8192, frames: int = 1) -> dict[str, Any]:
    """Profile ``frames`` renders of the rays [N, 3] with onnxruntime's profiler.

    One warm-up frame runs first; its events are dropped (the trace's model_run events delimit
    the calls). Returns:
        {"stages": {stage: {"ms": per-frame kernel ms, "share": of the kernel total}},
         "kernel_ms", "wall_ms" (per frame, from model_run), "kernel_vs_wall",
         "mlp_flops_per_ray", "mlp_gflops" (achieved), "rays", "by_op" ({stage: {op type: ms}}),
         "top_nodes": [the 8 slowest nodes of each stage], "rule"}.
    """
    o = np.ascontiguousarray(rays_o, np.float32)
    d = np.ascontiguousarray(rays_d, np.float32)
    calls_per_frame = -(-o.shape[0] // chunk)
    with tempfile.TemporaryDirectory(prefix="nerdf_profile_") as tmp:
        opts = session_options(threads)
        opts.enable_profiling = True
        opts.profile_file_prefix = os.path.join(tmp, "ort")
        opts.optimized_model_filepath = os.path.join(tmp, "optimized.onnx")
        sess = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
        for _ in range(1 + int(frames)):
            run_chunks(sess, o, d, chunk)
        trace = sess.end_profiling()
        events = _trace_events(trace)
        optimized = onnx.load(opts.optimized_model_filepath)

    stages = classify_nodes(optimized)
    runs = sorted((e for e in events if e.get("name") == "model_run"), key=lambda e: e["ts"])
    runs = runs[calls_per_frame:]  # drop the warm-up frame
    if not runs:
        raise ValueError(f"{model_path}: the profiler recorded no model_run after the warm-up")
    start = runs[0]["ts"]
    ops = {n.name: n.op_type for n in optimized.graph.node}
    per_node: dict[str, float] = collections.defaultdict(float)
    for e in events:
        name = e.get("name", "")
        if e.get("cat") != "Node" or not name.endswith("_kernel_time") or e["ts"] < start:
            continue
        per_node[name[:-len("_kernel_time")]] += float(e["dur"]) / 1000.0 / frames
    totals = {s: 0.0 for s in STAGES}
    for name, ms in per_node.items():
        totals[stages.get(name, "other")] += ms
    kernel_ms = sum(totals.values())
    wall_ms = sum(float(e["dur"]) for e in runs) / 1000.0 / frames
    flops = mlp_flops_per_row(optimized, stages)
    mlp_s = totals["mlp"] / 1000.0
    top = [kv for stage in STAGES[:3] for kv in sorted(
        ((n, ms) for n, ms in per_node.items() if stages.get(n, "other") == stage),
        key=lambda kv: -kv[1])[:8]]
    by_op: dict[str, dict[str, float]] = {s: collections.defaultdict(float) for s in STAGES}
    for name, ms in per_node.items():
        by_op[stages.get(name, "other")][ops.get(name, "?")] += ms
    return {
        "stages": {s: {"ms": round(totals[s], 3),
                       "share": totals[s] / kernel_ms if kernel_ms > 0 else None} for s in STAGES},
        "kernel_ms": round(kernel_ms, 3), "wall_ms": round(wall_ms, 3),
        "kernel_vs_wall": kernel_ms / wall_ms if wall_ms > 0 else None,
        "rays": int(o.shape[0]), "chunk": int(chunk), "frames": int(frames),
        "mlp_flops_per_ray": flops,
        "mlp_gflops": flops * o.shape[0] / mlp_s / 1e9 if mlp_s > 0 else None,
        "nodes": {s: sum(1 for v in stages.values() if v == s) for s in STAGES[:3]},
        "by_op": {s: {op: round(ms, 3) for op, ms in sorted(v.items(), key=lambda kv: -kv[1])}
                  for s, v in by_op.items() if v},
        "top_nodes": [{"node": n, "op": ops.get(n, "?"), "stage": stages.get(n, "other"),
                       "ms": round(ms, 3)} for n, ms in top],
        "rule": ("encoding = ancestors of the first MLP layer (the MatMul/Gemm fed by the encoding "
                 "Concat); mlp = that layer and the MatMul/Gemm/Add/Relu nodes reachable from it "
                 "through MLP ops only; rendering = the rest; shares of summed kernel time"),
    }


# --------------------------------------------------------------------------- GEMM ceiling


def _matmul_model(width: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    weight = numpy_helper.from_array(rng.standard_normal((width, width)).astype(np.float32), "w")
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["M", width])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["M", width])
    graph = helper.make_graph([helper.make_node("MatMul", ["x", "w"], ["y"], name="gemm")],
                              "gemm_ceiling", [x], [y], [weight])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return model.SerializeToString()


def _openblas_threads(threads: int | None) -> Callable[[], None]:
    """Best effort: set numpy's bundled OpenBLAS thread count; returns a function restoring it.
    (numpy has no public switch; without threadpoolctl we call the library directly.)"""
    if not threads:
        return lambda: None
    try:
        with open("/proc/self/maps") as fh:
            libs = {line.split()[-1] for line in fh if "openblas" in line.lower()}
        for path in libs:
            lib = ctypes.CDLL(path)
            for setter, getter in (("scipy_openblas_set_num_threads64_",
                                    "scipy_openblas_get_num_threads64_"),
                                   ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
                                   ("openblas_set_num_threads", "openblas_get_num_threads")):
                if hasattr(lib, setter) and hasattr(lib, getter):
                    old = int(getattr(lib, getter)())
                    getattr(lib, setter)(ctypes.c_int(int(threads)))
                    return lambda: getattr(lib, setter)(ctypes.c_int(old))
    except OSError:
        pass
    return lambda: None


def gemm_ceiling(width: int, rows: int = GEMM_ROWS, threads: int | None = None,
                 repeats: int = 3) -> dict[str, Any]:
    """fp32 GFLOP/s of one [rows, width] x [width, width] product: onnxruntime's single MatMul
    (the ceiling a graph's MLP layers can reach on this provider) and numpy (OpenBLAS)."""
    flops = 2.0 * rows * width * width
    rng = np.random.default_rng(1)
    x = rng.standard_normal((rows, width)).astype(np.float32)
    sess = ort.InferenceSession(_matmul_model(width), session_options(threads),
                                providers=["CPUExecutionProvider"])
    t_ort = best_of(lambda: sess.run(None, {"x": x}), repeats)
    w = rng.standard_normal((width, width)).astype(np.float32)
    restore = _openblas_threads(threads)
    try:
        t_np = best_of(lambda: x @ w, repeats)
    finally:
        restore()
    return {"rows": int(rows), "width": int(width), "threads": threads,
            "ort_matmul_gflops": flops / t_ort / 1e9, "numpy_gflops": flops / t_np / 1e9,
            "ceiling_gflops": flops / t_ort / 1e9, "ceiling": "onnxruntime MatMul"}


# --------------------------------------------------------------------------- ORT vs eager


def time_ort_and_torch(model_path: str | Path, module, rays_o: np.ndarray, rays_d: np.ndarray,
                       threads: int | None = None, chunk: int = 8192, repeats: int = 3
                       ) -> dict[str, float]:
    """Best-of-``repeats`` seconds for the same rays through onnxruntime (CPU, ORT_ENABLE_ALL)
    and through the torch module in eager mode (float32, inference mode, same chunk), the two
    interleaved so that they share the machine's load. torch's thread count is set to
    ``threads`` for the measurement and restored."""
    import torch

    from nerdf.export.parity import run_torch
    from nerdf.export.trace import GraphOutputs

    o = np.ascontiguousarray(rays_o, np.float32)
    d = np.ascontiguousarray(rays_d, np.float32)
    sess = ort.InferenceSession(str(model_path), session_options(threads),
                                providers=["CPUExecutionProvider"])
    wrapped = GraphOutputs(module.float().eval()).eval()
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        runners = {"ort": lambda: run_chunks(sess, o, d, chunk),
                   "torch_eager": lambda: run_torch(wrapped, o, d, chunk)}
        best = interleaved_best_of(runners, repeats)
    finally:
        torch.set_num_threads(old)
    return {"ort_seconds": best["ort"], "torch_eager_seconds": best["torch_eager"],
            "onnx_vs_torch_eager": best["torch_eager"] / best["ort"], "rays": int(o.shape[0]),
            "chunk": int(chunk), "repeats": int(repeats)}


def stage_breakdown(model_path: str | Path, module, rays_o: np.ndarray, rays_d: np.ndarray,
                    threads: int | None = None, chunk: int = 8192, repeats: int = 3,
                    gemm_rows: int = GEMM_ROWS, frames: int = 1) -> dict[str, Any]:
    """Profiler stages, MLP GFLOP/s against the GEMM ceiling at the MLP's width, and ORT against
    PyTorch eager, all on the same rays [N, 3] with the same threads.

    Args:
        module: the torch model the graph was exported from (a Student: ``config.width``,
            ``flops_per_ray()``), or None to skip the eager comparison.
    Returns:
        profile_model's dict plus "flops_per_ray", "ceiling" (gemm_ceiling), "mlp_vs_gemm_ceiling"
        and the keys of time_ort_and_torch.
    """
    out = profile_model(model_path, rays_o, rays_d, threads, chunk, frames)
    if module is not None and hasattr(module, "flops_per_ray"):
        out["flops_per_ray"] = int(module.flops_per_ray())
    width = int(getattr(getattr(module, "config", None), "width", 0) or 0)
    if not width:
        graph = onnx.load(str(model_path))
        shapes = [s for s in _initializer_shapes(graph).values() if len(s) == 2 and s[0] == s[1]]
        width = max((s[0] for s in shapes), default=256)
    out["ceiling"] = gemm_ceiling(width, gemm_rows, threads, repeats)
    achieved = out.get("mlp_gflops")
    out["mlp_vs_gemm_ceiling"] = (achieved / out["ceiling"]["ceiling_gflops"]
                                  if achieved else None)
    if module is not None:
        out.update(time_ort_and_torch(model_path, module, rays_o, rays_d, threads, chunk, repeats))
    return out
