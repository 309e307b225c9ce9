"""Feature tables stored in the graph at fewer bits (``nerdf-export --tables fp16|int8|auto``).

A student with the teacher's copied grid (``--grid vm``) carries most of its bytes in lookup
tables: initializers [rows, C] read by Gather (the planes' and lines' texels). Only the gathered
rows are needed at full precision, so a table can be stored compactly and widened after the
lookup:

    fp16:  Gather(table_fp16, idx) -> Cast(float)                          (half the bytes)
    int8:  Gather(table_int8, idx) -> Cast(float) -> Mul(scale[C])         (a quarter; one
           symmetric scale per column, scale_c = max_r |table[r, c]| / 127)

Both run on onnxruntime's CPU provider (Gather is type-generic; no fp16 arithmetic happens).
Which format ships is measured (``choose_tables`` in export/precision.py): the most compact one that loses
at most TABLE_LOSS_DB against the fp32 graph.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

TABLE_FORMATS = ("fp32", "fp16", "int8", "auto")
TABLE_LOSS_DB = 0.1        # the most a compact table may cost (PSNR against the fp32 graph)
# Without held-out images, the compact graph must match fp32 this closely: an independent error
# 16.3 dB under the model's own error adds 0.1 dB to it; for models up to 35 dB that is 51.3 dB.
TABLE_VS_FP32_DB = 51.3
MIN_TABLE_VALUES = 256     # smaller Gather sources (index constants, short lines) stay as they are


def table_initializers(model: onnx.ModelProto) -> dict[str, onnx.TensorProto]:
    """The float32 1-D or 2-D initializers of at least MIN_TABLE_VALUES values that feed only
    Gathers as their data input (the feature tables, and a baked density lattice's values), by
    name."""
    inits = {i.name: i for i in model.graph.initializer}
    gathered, other_use = set(), set()
    for node in model.graph.node:
        for k, name in enumerate(node.input):
            if name not in inits:
                continue
            (gathered if node.op_type == "Gather" and k == 0 else other_use).add(name)
    return {name: inits[name] for name in gathered - other_use
            if inits[name].data_type == TensorProto.FLOAT and len(inits[name].dims) in (1, 2)
            and int(np.prod(inits[name].dims)) >= MIN_TABLE_VALUES}


def table_bytes(model: onnx.ModelProto) -> int:
    """Bytes the feature tables occupy in ``model`` as stored."""
    inits = {i.name: i for i in model.graph.initializer}
    names = set(table_initializers(model)) | {n.input[0] for n in model.graph.node
                                              if n.op_type == "Gather" and n.input[0] in inits
                                              and inits[n.input[0]].data_type != TensorProto.FLOAT}
    return int(sum(numpy_helper.to_array(inits[n]).nbytes for n in names))


def quantize_columns(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 per column: table [rows, C] -> (q int8 [rows, C], scale float32 [C]) with
    table ~= q * scale. An all-zero column gets scale 1 (q = 0 there)."""
    peak = np.abs(table).max(axis=0)
    scale = np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)
    q = np.clip(np.rint(table / scale), -127, 127).astype(np.int8)
    return q, scale


def compress_tables(model: onnx.ModelProto, fmt: str) -> tuple[onnx.ModelProto, dict]:
    """A copy of ``model`` with its feature tables stored as ``fmt`` ("fp16" or "int8").

    Returns (model, report): report has "tables" (how many), "bytes_before", "bytes_after".
    The graph's inputs, outputs and every other node are unchanged.
    """
    if fmt not in ("fp16", "int8"):
        raise ValueError(f"table format must be fp16 or int8, got {fmt!r}")
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    tables = table_initializers(out)
    before = sum(int(np.prod(t.dims)) * 4 for t in tables.values())
    after = 0
    new_inits = []
    for name, init in tables.items():
        values = numpy_helper.to_array(init)
        if fmt == "fp16":
            stored = values.astype(np.float16)
            new_inits.append(numpy_helper.from_array(stored, name))
        else:
            # a 1-D table is one column: one scale, which broadcasts over its gathered values
            stored, scale = quantize_columns(values.reshape(values.shape[0], -1))
            stored = stored.reshape(values.shape)
            new_inits.append(numpy_helper.from_array(stored, name))
            new_inits.append(numpy_helper.from_array(scale, name + "_scale"))
            after += scale.nbytes
        after += stored.nbytes
    keep = [i for i in graph.initializer if i.name not in tables]
    del graph.initializer[:]
    graph.initializer.extend(keep + new_inits)

    nodes = []
    for node in graph.node:
        nodes.append(node)
        if node.op_type != "Gather" or node.input[0] not in tables:
            continue
        result = node.output[0]
        raw = result + "_stored"
        node.output[0] = raw
        if fmt == "fp16":
            nodes.append(helper.make_node("Cast", [raw], [result], to=TensorProto.FLOAT,
                                          name=node.name + "_widen"))
        else:
            wide = result + "_wide"
            nodes.append(helper.make_node("Cast", [raw], [wide], to=TensorProto.FLOAT,
                                          name=node.name + "_widen"))
            nodes.append(helper.make_node("Mul", [wide, node.input[0] + "_scale"], [result],
                                          name=node.name + "_scale"))
    del graph.node[:]
    graph.node.extend(nodes)   # each Gather's old output is now its Cast's (or Mul's): same type
    onnx.checker.check_model(out)
    return out, {"tables": len(tables), "bytes_before": int(before), "bytes_after": int(after)}
