"""A model repository for NVIDIA Triton Inference Server's onnxruntime backend: serving that scales
past one box on an engine others maintain.

    REPO/
      NAME/
        config.pbtxt        platform onnxruntime_onnx, dynamic batching on the ray dimension
        1/model.onnx        the exported graph, unchanged

A nerdf graph is a function of rays, so the ray dimension is Triton's batch dimension: requests
of any number of rays (a tile, a frame, a client's foveated subset) are queued and batched into
``preferred`` sizes. Per ray the inputs are rays_o [3], rays_d [3] and the outputs rgb [3],
depth and opacity (scalars: dims [1] reshaped to []). A frame model (upsample > 1) takes rays as a
2-D map and cannot be cut into batches of rays; it is refused.

    tritonserver --model-repository=REPO        # e.g. in nvcr.io/nvidia/tritonserver:<yy.mm>-py3
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import onnx

from nerdf.runtime import contract
from nerdf.runtime.files import build_folder

MAX_BATCH = 65536
PREFERRED = (8192, 16384, 32768)
QUEUE_DELAY_US = 2000


class TritonError(ValueError):
    """The model cannot be served by Triton as a ray-batched model (the message says why)."""


def config_text(name: str, kind: str = "KIND_CPU", max_batch: int = MAX_BATCH,
                preferred: tuple[int, ...] = PREFERRED, instances: int = 1) -> str:
    """config.pbtxt (protobuf text format of Triton's ModelConfig) for a nerdf ray graph."""
    def tensor(tname: str, dims: list[int], scalar: bool = False) -> str:
        reshape = " reshape: { shape: [ ] }" if scalar else ""
        return (f"  {{ name: \"{tname}\" data_type: TYPE_FP32 dims: [ "
                f"{', '.join(map(str, dims))} ]{reshape} }}")

    inputs = ",\n".join(tensor(n, [3]) for n in contract.INPUTS)
    outputs = ",\n".join(tensor(n, [3]) if n == "rgb" else tensor(n, [1], scalar=True)
                         for n in contract.OUTPUTS)
    sizes = ", ".join(str(p) for p in preferred if p <= max_batch)
    return (f"# nerdf model repository entry (export/triton.py); ray dimension = batch\n"
            f"name: \"{name}\"\nplatform: \"onnxruntime_onnx\"\nmax_batch_size: {max_batch}\n"
            f"input [\n{inputs}\n]\noutput [\n{outputs}\n]\n"
            f"dynamic_batching {{\n  preferred_batch_size: [ {sizes} ]\n"
            f"  max_queue_delay_microseconds: {QUEUE_DELAY_US}\n}}\n"
            f"instance_group [ {{ count: {instances} kind: {kind} }} ]\n")


def check_graph(model: onnx.ModelProto, source: str) -> None:
    """TritonError unless the graph is a ray graph: inputs and outputs of the contract, each with
    a dynamic first (ray) dimension and the per-ray shape the config declares."""
    props = {p.key: p.value for p in model.metadata_props}
    upsample = json.loads(props.get("upsample", "null") or "null")
    if upsample:
        raise TritonError(f"{source}: a frame model (upsample {upsample.get('factor')}) takes a 2-D "
                          f"ray map; Triton batches rays, so export the per-ray student instead")
    want = {"rays_o": [3], "rays_d": [3], "rgb": [3], "depth": [], "opacity": []}
    found = {v.name: v for v in list(model.graph.input) + list(model.graph.output)}
    for name, per_ray in want.items():
        if name not in found:
            raise TritonError(f"{source}: the graph has no tensor {name!r}")
        dims = found[name].type.tensor_type.shape.dim
        if not dims or dims[0].HasField("dim_value"):
            raise TritonError(f"{source}: {name}'s first dimension is not dynamic (the ray batch)")
        rest = [d.dim_value for d in dims[1:]]
        if rest != per_ray:
            raise TritonError(f"{source}: {name} is [N, {rest}], Triton config says [N, {per_ray}]")


def write_repository(onnx_path: str | Path, repo: str | Path, name: str | None = None,
                     kind: str = "KIND_CPU") -> Path:
    """Write REPO/NAME/{config.pbtxt, 1/model.onnx} for an exported nerdf model (all or nothing:
    built beside, renamed into place). Returns the model's folder."""
    onnx_path, repo = Path(onnx_path), Path(repo)
    name = name or onnx_path.stem.replace(".", "_")
    if not name.replace("_", "").replace("-", "").isalnum():
        raise TritonError(f"Triton model name {name!r}: use letters, digits, '-' and '_'")
    check_graph(onnx.load(str(onnx_path), load_external_data=False), str(onnx_path))
    def fill(tmp: Path) -> None:
        (tmp / "1").mkdir()
        shutil.copyfile(onnx_path, tmp / "1" / "model.onnx")
        (tmp / "config.pbtxt").write_text(config_text(name, kind))

    build_folder(repo / name, fill)
    return repo / name
