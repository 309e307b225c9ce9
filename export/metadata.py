"""What an exported model file carries, and how it reaches the disk.

- the contract metadata (runtime/contract.py) of a student or any other module, completed by the
  exporter's own keys (full_metadata) and written into ``metadata_props`` (set_metadata);
- the file itself: each candidate is saved (fsync'd) to a temp file beside the target
  (temp_model_path), renamed over the target only once its checks pass.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import onnx
from torch import nn

from nerdf.export.errors import ExportError
from nerdf.export.rays import upsample_factor
from nerdf.runtime import contract
from nerdf.runtime.contract import SceneInfo
from nerdf.runtime.files import temp_beside
from nerdf.runtime.upsampling import HALO


def as_scene(scene: SceneInfo | dict) -> SceneInfo:
    """A SceneInfo, from itself or from its dict (metadata may carry either)."""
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
        if cfg.get("upsample_texture"):
            meta["upsample"]["texture_channels"] = int(cfg["upsample_texture"]["channels"])
        if cfg.get("upsample_shading_slabs"):
            meta["upsample"]["shading_slabs"] = int(cfg["upsample_shading_slabs"])
        meta["flops_per_pixel"] = float(student.flops_per_pixel())
    return meta


def module_metadata(module: nn.Module, head: str) -> dict[str, Any]:
    """Contract metadata of any module with ``config`` (dict or dataclass), ``scene`` and
    ``flops_per_ray()``, e.g. the NeRF teacher (head "nerf")."""
    cfg = module.config
    cfg = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)
    return {"head": head, "scene": as_scene(module.scene).to_dict(), "model": cfg,
            "flops_per_ray": int(module.flops_per_ray())}


def n_params(module: nn.Module) -> int:
    """The module's parameter count (recorded as ``params``)."""
    return int(sum(p.numel() for p in module.parameters()))


def full_metadata(meta: dict[str, Any], module: nn.Module, exporter: str, opset: int,
                   precision: str, parity: float) -> dict[str, Any]:
    for key in ("head", "scene", "model", "flops_per_ray"):
        if key not in meta:
            raise ExportError(f"export metadata lacks {key!r}")
    out = dict(meta)
    out["nerdf_format_version"] = contract.FORMAT_VERSION
    out["scene"] = as_scene(meta["scene"]).to_dict()
    out["flops_per_ray"] = int(meta["flops_per_ray"])
    out["parity_max_abs"] = float(parity)
    out["exporter"] = exporter
    out["opset"] = int(opset)
    out["precision"] = precision
    out["params"] = n_params(module)
    if out["head"] not in contract.HEADS:
        raise ExportError(f"export metadata head {out['head']!r} is not one of {contract.HEADS}")
    return out


def set_metadata(model: onnx.ModelProto, meta: dict[str, Any]) -> None:
    del model.metadata_props[:]
    for key, value in contract.encode_metadata(meta).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value


def metadata_dict(model: onnx.ModelProto) -> dict[str, Any]:
    """metadata_props as JSON values (what set_metadata wrote)."""
    return {p.key: json.loads(p.value) for p in model.metadata_props}


def temp_model_path(target: Path) -> Path:
    """The temp file the model is written to before parity passes (runtime.files.temp_beside);
    the rename over ``target`` happens only after it does."""
    return Path(temp_beside(target, suffix=".tmp.onnx"))


def save_model(model: onnx.ModelProto, path: Path) -> None:
    with open(path, "wb") as fh:
        fh.write(model.SerializeToString())
        fh.flush()
        os.fsync(fh.fileno())


def int8_path_for(out_path: str | Path) -> Path:
    """scene.onnx -> scene.int8.onnx (beside it)."""
    p = Path(out_path)
    stem = p.name[:-5] if p.name.endswith(".onnx") else p.name
    return p.with_name(f"{stem}.int8.onnx")
