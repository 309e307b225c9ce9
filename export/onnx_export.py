"""Export a NeRDF student (or the NeLF baseline, or a NeRF-MLP teacher) as one ONNX graph.

    module.forward(rays_o [N,3], rays_d [N,3]) -> {"rgb", "depth", "opacity", ...}
        --wrap--> (rgb [N,3], depth [N], opacity [N])  --torch.onnx.export-->  scene.onnx

Encoding, MLP, Fourier decoding and compositing all run inside the graph; the scene constants are
folded in. ``metadata_props`` follow ``nerdf.runtime.contract``. A file is only written once the
graph, run by onnxruntime (CPU, ORT_ENABLE_ALL: what users run), reproduces PyTorch on random rays
of the scene's frustum (and on held-out camera rays when given) to ``PARITY_TOL`` in rgb.
``int8=True`` also writes a dynamically quantised copy (MLP weights int8, MatMul only) and reports
what the quantisation costs.

This module holds the entry points (export_module and the student / teacher wrappers) and the
order of the steps; each step lives in its own module:

- export/trace.py: torch.onnx tracing and the exact graph rewrites;
- export/parity.py: running ONNX beside PyTorch, and the parity check;
- export/precision.py: int8, fp16 and compact tables, and the ``--precision auto`` choice;
- export/speed.py: the timings (frames per second, microseconds a ray);
- export/metadata.py: the contract metadata and the atomic file writes.
"""

from __future__ import annotations

import copy
import math
import os
import time
from pathlib import Path
from typing import Any

import onnx
from torch import nn

from nerdf.export.errors import ExportError
from nerdf.export.metadata import (
    as_scene,
    full_metadata,
    int8_path_for,
    metadata_dict,
    module_metadata,
    n_params,
    save_model,
    set_metadata,
    student_metadata,
    temp_model_path,
)
from nerdf.export.parity import PARITY_TOL, check_parity, cpu_session, parity_views
from nerdf.export.precision import (
    PRECISIONS,
    choose_precision,
    choose_tables,
    convert_fp16,
    export_int8,
)
from nerdf.export.rays import PARITY_RAYS
from nerdf.export.speed import benchmark
from nerdf.export.tables import TABLE_FORMATS, table_initializers
from nerdf.export.trace import (
    GraphOutputs,
    graph_audit,
    op_histogram,
    optimize_graph,
    optimized_histogram,
    trace_to_onnx,
)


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
    _check_options(precision, tables)
    scene = as_scene(meta["scene"])
    module = module.float().eval()
    if not out_path.parent.is_dir():
        raise ExportError(f"{out_path}: output folder {out_path.parent} does not exist")
    start = time.perf_counter()
    model, exporter = trace_to_onnx(module, scene, opset, exporter)
    passes = optimize_graph(model) if optimize else []
    if passes:
        meta = {**meta, "graph_passes": passes}
    graph = _Graph(meta, module, exporter, opset)

    tmp_files: list[Path] = []
    try:
        tmp = temp_model_path(out_path)
        tmp_files.append(tmp)
        set_metadata(model, graph.metadata("fp32", math.nan))
        save_model(model, tmp)
        parity, worst, renders = check_parity(
            GraphOutputs(module).eval(), cpu_session(tmp),
            parity_views(module, scene, n_parity_rays, seed, held_out_rays), tolerance, out_path)
        model, table_report = _write_fp32(graph, model, worst, tables, renders, tmp)
        report: dict[str, Any] = {
            "path": str(out_path), "exporter": exporter, "opset": opset,
            "head": meta["head"], "flops_per_ray": int(meta["flops_per_ray"]), "graph_passes": passes,
            "params": n_params(module), "parity": parity, "parity_max_abs": worst,
            "parity_tolerance": tolerance, "ops": op_histogram(model), "audit": graph_audit(model),
            "ops_optimized": optimized_histogram(tmp),
        }
        if table_report is not None:
            report["tables"] = table_report

        final_int8, tmp8 = None, None
        if int8 or precision in ("int8", "auto"):
            final_int8, tmp8 = _int8_copy(report, graph, model, renders, out_path, int8,
                                          int8_path)
            tmp_files.append(tmp8)
        if bench:
            paths = {"ort_fp32": tmp}
            if tmp8 is not None:
                paths["ort_int8"] = tmp8
            report["fps"] = benchmark(paths, module, scene)

        _ship_precision(report, graph, precision, model, tmp, tmp8, renders, scene)
        os.replace(tmp, out_path)
        report["size_mb"] = out_path.stat().st_size / 1e6
        if final_int8 is not None:
            os.replace(tmp8, final_int8)
            report["int8"]["size_mb"] = final_int8.stat().st_size / 1e6
        report["seconds"] = time.perf_counter() - start
        return report
    finally:
        for p in tmp_files:
            p.unlink(missing_ok=True)


class _Graph:
    """What every file of one export shares: its metadata, module, exporter and opset."""

    def __init__(self, meta: dict[str, Any], module: nn.Module, exporter: str, opset: int) -> None:
        self.meta, self.module, self.exporter, self.opset = meta, module, exporter, opset

    def metadata(self, precision: str, parity: float) -> dict[str, Any]:
        return full_metadata(self.meta, self.module, self.exporter, self.opset, precision, parity)


def _check_options(precision: str, tables: str) -> None:
    if precision not in PRECISIONS:
        raise ExportError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if tables not in TABLE_FORMATS:
        raise ExportError(f"tables must be one of {', '.join(TABLE_FORMATS)}, got {tables!r}")
    if tables != "fp32" and precision == "fp16":
        raise ExportError("--tables applies to fp32 and int8 graphs; an fp16 graph stores its "
                          "tables in fp16 already")


def _write_fp32(graph: _Graph, model: onnx.ModelProto, worst: float, tables: str, renders: list,
                tmp: Path) -> tuple[onnx.ModelProto, dict | None]:
    """Write the fp32 graph that passed parity to ``tmp``, its feature tables stored as
    ``tables`` asks (choose_tables); returns (the model written, the tables report or None)."""
    # The final file carries its own measured parity (of the fp32 graph, before any compact
    # tables: their cost is measured as a PSNR loss instead).
    set_metadata(model, graph.metadata("fp32", worst))
    table_report = None
    if tables != "fp32" and table_initializers(model):
        model, table_report = choose_tables(model, tables, renders, tmp)
        set_metadata(model, {**metadata_dict(model), "tables": table_report})
    save_model(model, tmp)
    return model, table_report


def _int8_copy(report: dict[str, Any], graph: _Graph, model: onnx.ModelProto, renders: list,
               out_path: Path, keep: bool, int8_path: str | Path | None
               ) -> tuple[Path | None, Path]:
    """Quantise to a temp file and record what it costs in ``report["int8"]``. Returns (where
    the copy is to be written beside the fp32 file, or None when ``keep`` is false and it only
    serves the precision choice; the temp file)."""
    final = Path(int8_path) if int8_path else int8_path_for(out_path)
    report["int8"], tmp8 = export_int8(model, graph.meta, graph.module, graph.exporter,
                                       graph.opset, final, renders)
    if not keep:
        report["int8"].update(path=None, size_mb=None)
        return None, tmp8
    return final, tmp8


def _ship_precision(report: dict[str, Any], graph: _Graph, precision: str,
                    model: onnx.ModelProto, tmp: Path, tmp8: Path | None, renders: list,
                    scene) -> None:
    """Leave at ``tmp`` the graph of the precision asked for (fp16: converted and checked; int8
    or auto: the chosen one, the choice in its metadata), and record it in ``report``."""
    report["precision"] = precision if precision in ("fp32", "fp16") else None
    if precision == "fp16":
        report["fp16"] = convert_fp16(model, graph.meta, graph.module, graph.exporter,
                                      graph.opset, tmp, renders)
    elif precision != "fp32":
        choice = (choose_precision(tmp, tmp8, report["int8"], scene, module=graph.module)
                  if precision == "auto"
                  else {"chosen": "int8", "rule": "asked for (--precision int8)"})
        report["precision_choice"] = choice
        report["precision"] = choice["chosen"]
        # What ships is always written at tmp (renamed to out_path by the caller), with the
        # choice in its metadata; an int8 copy asked for with --int8 stays beside as it is.
        shipped = onnx.load(str(tmp8 if choice["chosen"] == "int8" else tmp))
        set_metadata(shipped, {**metadata_dict(shipped), "precision_choice": choice})
        save_model(shipped, tmp)


DENSITY_LATTICE = ("auto", "on", "off")


def export_student(student: nn.Module, out_path: str | Path, opset: int = 17, int8: bool = False,
                   held_out_rays: Any = None, density_lattice: str = "auto",
                   **kwargs) -> dict[str, Any]:
    """Export a train.student.Student (fourier or rgb head) with its contract metadata.

    See export_module for the arguments and the report; ``extra_meta`` (a dict of JSON-able
    values) adds keys to the metadata. ``density_lattice``: "auto" and "on" export a vm
    student's density as a lattice baked from its tables (``bake_density_lattice``: the same
    answers, 3.2x the frame rate on horns, 3.5x the table bytes), on a copy, so ``student`` is
    left as it is; "on" refuses a student without VM density tables; "off" keeps the tables.
    The report says which (``density_lattice``).
    """
    if density_lattice not in DENSITY_LATTICE:
        raise ValueError(f"density_lattice must be one of {DENSITY_LATTICE}, got "
                         f"{density_lattice!r}")
    baked = False
    if density_lattice != "off":
        from nerdf.train.teacher_features import bake_density_lattice, has_vm_density

        if has_vm_density(student):
            student = copy.deepcopy(student)
            baked = bake_density_lattice(student)
        elif density_lattice == "on":
            raise ExportError("--density-lattice on needs a vm student (nerdf-train student "
                              "--grid vm) whose density is still its VM tables")
    meta = {**student_metadata(student), **kwargs.pop("extra_meta", {})}
    report = export_module(student, meta, out_path, opset, int8, held_out_rays, **kwargs)
    report["density_lattice"] = baked
    return report



def export_teacher(teacher: nn.Module, out_path: str | Path, opset: int = 17, int8: bool = False,
                   held_out_rays: Any = None, **kwargs) -> dict[str, Any]:
    """Export a NeRF-MLP teacher (train.nerf_teacher.NerfTeacher) with head "nerf"."""
    meta = {**module_metadata(teacher, "nerf"), **kwargs.pop("extra_meta", {})}
    return export_module(teacher, meta, out_path, opset, int8, held_out_rays, **kwargs)

