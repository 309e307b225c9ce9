"""Lower-precision graphs and what they cost: int8, fp16 and compact feature tables.

- int8 (``export_int8``): MLP weights dynamically quantised (MatMul only, ``quantize_int8``
  after ``gemm_to_matmul``), scored against the fp32 graph and the held-out images;
- fp16 (``convert_fp16``): weights and arithmetic in half precision for GPU providers, checked
  against PyTorch to PARITY_TOL_FP16;
- tables (``choose_tables``): a ``--grid vm`` student's feature tables stored in fp16 or int8
  (export/tables.py) where that costs at most TABLE_LOSS_DB;
- ``choose_precision``: what ``--precision auto`` ships, measured on this machine.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper
from torch import nn

from nerdf.export.errors import ExportError
from nerdf.export.metadata import full_metadata, save_model, set_metadata, temp_model_path
from nerdf.export.parity import cpu_session, output_errors, run_session
from nerdf.export.speed import PRECISION_TIMING_RAYS, time_rays
from nerdf.export.tables import TABLE_LOSS_DB, TABLE_VS_FP32_DB, compress_tables
from nerdf.export.trace import op_histogram
from nerdf.runtime import cpu
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.metrics import psnr

PRECISIONS = ("fp32", "int8", "auto", "fp16")   # what export_module's ``precision`` accepts
# --precision auto: int8 ships only when it is faster here and loses at most this much PSNR.
PRECISION_LOSS_DB = 0.3
# Without images to score against, int8 must match the fp32 render this closely instead: extra
# noise of MSE e on a model of MSE m costs 10 log10(1 + e/m) dB, <= 0.3 dB when e <= 0.072 m,
# i.e. PSNR(int8 vs fp32) >= PSNR(model) + 11.4 dB; for models up to 35 dB that is 46.4 dB.
PRECISION_VS_FP32_DB = 46.4
# fp16 (weights and arithmetic; inputs and outputs stay float32): for GPU providers, where it
# halves memory traffic. Its parity bound against PyTorch float32 (issue 15).
PARITY_TOL_FP16 = 1e-3
# quantize_dynamic names the nodes it creates from these; kept so the report can tell them apart.
_QUANT_PREFIX = "nerdf_mlp_"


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


def export_int8(model: onnx.ModelProto, meta: dict, module: nn.Module, exporter: str, opset: int,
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
            tmp8 = temp_model_path(final)
            candidates[per_channel] = {"path": tmp8}
            quantize_int8(model, tmp8, per_channel)
            sess8 = cpu_session(tmp8)
            outs = [run_session(sess8, v["rays_o"], v["rays_d"]) for v, _, _ in renders]
            errs = [output_errors(o8, got) for o8, (_, _, got) in zip(outs, renders)]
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
    set_metadata(int8_model, {**full_metadata(meta, module, exporter, opset, "int8", worst),
                               "quantization": {"method": "onnxruntime quantize_dynamic",
                                                "weights": "int8 (7-bit range)", "ops": ["MatMul"],
                                                "per_channel": best_pc}})
    save_model(int8_model, tmp8)
    report["ops"] = op_histogram(int8_model)
    return report, tmp8


def _as_image(rgb: np.ndarray, shape: tuple) -> np.ndarray:
    """Rendered rgb as an image of ``shape``: rays [H*W, 3] reshaped, a frame [>=H, >=W, 3] cropped."""
    if rgb.ndim == 3:
        return rgb[:shape[0], :shape[1]]
    return rgb.reshape(shape)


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


def convert_fp16(model: onnx.ModelProto, meta: dict, module: nn.Module, exporter: str,
                  opset: int, path: Path, renders: list) -> dict:
    """Rewrite ``path`` as the fp16 graph (float32 inputs and outputs) once it matches PyTorch
    float32 within PARITY_TOL_FP16 on the parity rays and views; ExportError otherwise."""
    from onnxruntime.transformers.float16 import convert_float_to_float16

    half = convert_float_to_float16(model, keep_io_types=True, disable_shape_infer=False)
    half = onnx.load_from_string(half.SerializeToString())
    del half.metadata_props[:]
    save_model(half, path)
    sess = cpu_session(path)
    worst = 0.0
    for view, ref, _ in renders:
        err = output_errors(run_session(sess, view["rays_o"], view["rays_d"]), ref)
        worst = max(worst, err["rgb_max_abs"])
    if not worst <= PARITY_TOL_FP16:
        raise ExportError(f"{path}: the fp16 graph's rgb differs from PyTorch by {worst:.3g} "
                          f"(> {PARITY_TOL_FP16:g}); nothing written")
    set_metadata(half, full_metadata(meta, module, exporter, opset, "fp16", worst))
    save_model(half, path)
    return {"parity_max_abs": worst, "parity_tolerance": PARITY_TOL_FP16}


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
            save_model(small, probe)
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
