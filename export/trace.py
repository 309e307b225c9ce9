"""Tracing a module to ONNX, the exact graph rewrites applied after it, and graph inspection.

    module.forward(rays_o, rays_d) -> {"rgb", "depth", "opacity", ...}
        --GraphOutputs--> (rgb, depth, opacity)  --trace_to_onnx (torch.onnx)-->  ModelProto

``optimize_graph`` then applies GRAPH_PASSES (rewrites that keep the function; parity is checked
afterwards); ``op_histogram``, ``graph_audit`` and ``optimized_histogram`` describe the graph for
the export report.
"""

from __future__ import annotations

import collections
import io
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, numpy_helper
from torch import nn

from nerdf.export.errors import ExportError
from nerdf.export.rays import parity_rays, scene_camera, upsample_factor
from nerdf.runtime import contract
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.model import session_options
from nerdf.runtime.upsampling import frame_rays

TRACE_RAYS = 64          # example rays torch.onnx traces the module on (N stays dynamic)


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


def _exporter_name(kind: str) -> str:
    return f"torch.onnx {kind} (torch {torch.__version__.split('+')[0]})"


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


# Constant tensors at least this large become initializers (below: index constants and such).
MIN_INITIALIZER_VALUES = 256


def constants_as_initializers(model: onnx.ModelProto) -> int:
    """Move large Constant nodes (tensors of >= MIN_INITIALIZER_VALUES values) into initializers
    of the same name, in place; returns the count.

    torch.onnx writes a module's non-persistent buffers (a vm student's density integral,
    rebuilt on load rather than checkpointed) as Constant nodes, where ``--tables`` and the
    size report look only at initializers. onnxruntime treats the two alike.
    """
    nodes, count = [], 0
    for node in model.graph.node:
        value = next((a for a in node.attribute if a.name == "value"), None) \
            if node.op_type == "Constant" and len(node.attribute) == 1 else None
        if value is None or value.type != onnx.AttributeProto.TENSOR or \
                int(np.prod(value.t.dims)) < MIN_INITIALIZER_VALUES:
            nodes.append(node)
            continue
        tensor = onnx.TensorProto()
        tensor.CopyFrom(value.t)
        tensor.name = node.output[0]
        model.graph.initializer.append(tensor)
        count += 1
    if count:
        del model.graph.node[:]
        model.graph.node.extend(nodes)
    return count


GRAPH_PASSES = {"softplus_as_exp_log": rewrite_softplus,
                "constants_as_initializers": constants_as_initializers}


def optimize_graph(model: onnx.ModelProto) -> list[str]:
    """Apply GRAPH_PASSES in place (exact rewrites; parity is checked afterwards).
    Returns the names of the passes that changed something."""
    applied = [name for name, fn in GRAPH_PASSES.items() if fn(model)]
    onnx.checker.check_model(model)
    return applied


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
