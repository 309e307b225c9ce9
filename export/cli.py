"""nerdf-export: a trained checkpoint -> one ONNX graph (plus an optional int8 copy).

    nerdf-export checkpoint.pt [-o scene.onnx] [--int8] [--precision fp32|int8|auto|fp16]
                 [--opset 17] [--data DATA]
                 [--max-views 4] [--no-bench] [--web DIR] [--json] [--debug]

Students (fourier or rgb head) and NeRF teachers (head "nerf") export. With --data, the held-out
(test) views of that dataset are checked for parity too, and --int8 reports the PSNR the
quantised model loses on them against the dataset images. Exit status: 0 written, 2 bad input
(missing / corrupt / wrong-version checkpoint, bad dataset, unwritable output), 1 internal error
(including a graph that fails the parity check). No output file is left behind on failure.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from nerdf.runtime.cli_common import add_debug, add_output, add_version, emit, run_command

PROG = "nerdf-export"
DEFAULT_MAX_VIEWS = 4


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Export a nerdf checkpoint (student or NeRF "
                                "teacher) as one ONNX graph with the nerdf metadata.")
    add_version(p)
    p.add_argument("checkpoint", help="checkpoint .pt written by nerdf-train")
    add_output(p, "model file to write (default: the checkpoint's name with .onnx)")
    p.add_argument("--int8", action="store_true", help="also write a dynamically quantised int8 "
                   "copy (NAME.int8.onnx beside the output) and report its error")
    p.add_argument("--precision", choices=["fp32", "int8", "auto", "fp16"], default="fp32",
                   help="what the output holds: fp32 (default), int8 (dynamically quantised), "
                        "auto: int8 only where it is faster on this CPU and loses <= 0.3 dB "
                        "(measured here, recorded in the metadata as precision_choice), or fp16 "
                        "for GPU providers (parity <= 1e-3)")
    p.add_argument("--tables", choices=["fp32", "fp16", "int8", "auto"], default="fp32",
                   help="how a student's feature tables (vm tables, density lattice, Gather-read "
                        "planes) are stored: fp32 (default), fp16, int8 (one scale per column), "
                        "or auto: the most compact "
                        "that loses <= 0.1 dB (against --data's images, else vs fp32 renders)")
    p.add_argument("--plane-lookup", choices=["gather", "gridsample"], default="gather",
                   help="how a --grid planes student reads its planes in the graph: gather "
                        "(default: four Gathers and a weighted sum, faster on onnxruntime's CPU "
                        "provider) or the GridSample node; the same numbers either way")
    p.add_argument("--density-lattice", choices=["auto", "on", "off"], default="auto",
                   help="a vm student (--grid vm): its density tables baked into a dense lattice "
                        "in the graph, exact at their resolution: 8 reads a path point instead of "
                        "6 per density component (3.2x the frame rate on horns, 3.5x the table "
                        "bytes; --tables fp16 halves them). auto (default): for every vm student; "
                        "on: refuse any other; off: keep the compact VM tables")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--exporter", choices=["torchscript", "dynamo"], default="torchscript",
                   help="torch exporter: torchscript (default; dynamo if tracing fails) or "
                        "dynamo (torch.onnx.export(dynamo=True) only, ~15x slower to export)")
    p.add_argument("--triton", metavar="REPO",
                   help="also write a model repository for NVIDIA Triton's onnxruntime backend: "
                        "REPO/NAME/config.pbtxt (dynamic batching on the ray dimension) and "
                        "REPO/NAME/1/model.onnx")
    p.add_argument("--triton-name", default=None,
                   help="the model's name in the Triton repository (default: the output's stem)")
    p.add_argument("--triton-kind", choices=["cpu", "gpu"], default="cpu",
                   help="Triton instance kind (KIND_CPU or KIND_GPU; default cpu)")
    p.add_argument("--web", metavar="DIR",
                   help="also write a static web bundle into DIR: the viewer page rendering the "
                        "graph in the browser with onnxruntime-web (export/web_bundle.py; host it "
                        "with python -m nerdf.runtime.viewer DIR)")
    p.add_argument("--data", help="dataset folder (or builtin:forward|orbit) whose test views are "
                   "checked for parity and score the int8 copy")
    p.add_argument("--max-views", type=int, default=DEFAULT_MAX_VIEWS,
                   help=f"held-out views used from --data (default {DEFAULT_MAX_VIEWS})")
    p.add_argument("--no-bench", action="store_true", help="skip the 128x96 speed measurement")
    p.add_argument("--json", action="store_true", help="print the report as one JSON document")
    add_debug(p)
    return p


def _default_output(checkpoint: Path) -> Path:
    return checkpoint.with_suffix(".onnx")


def load_exportable(path: str | Path):
    """(module, kind) from a checkpoint: ("student", Student) or ("teacher", NerfTeacher).

    Raises CheckpointError naming the file and field.
    """
    from nerdf.train.checkpoint import CheckpointError, load_checkpoint

    data = load_checkpoint(path)
    if data["kind"] == "student":
        from nerdf.train.distill import load_student
        try:
            return load_student(path)[0], "student"
        except CheckpointError as err:
            # torch's load_state_dict messages span lines; the CLI promises one line.
            text = " ".join(str(err).split())
            raise CheckpointError(text if len(text) <= 400 else text[:397] + "...") from None
    if data["kind"] == "teacher":
        model_type = data["model"].get("type") if isinstance(data["model"], dict) else None
        if model_type != "nerf":
            raise CheckpointError(f"{path}: only NeRF teachers export to ONNX (model.type "
                                  f"{model_type!r})")
        from nerdf.train.teachers import load_teacher
        return load_teacher(path), "teacher"
    raise CheckpointError(f"{path}: kind {data['kind']!r} is neither 'student' nor 'teacher'")


def check_finite_weights(module, path) -> None:
    """CheckpointError naming the first tensor with NaN or Inf: such a model renders garbage."""
    import torch

    from nerdf.train.checkpoint import CheckpointError

    for name, tensor in module.state_dict().items():
        if torch.is_floating_point(tensor) and not torch.isfinite(tensor).all():
            bad = int((~torch.isfinite(tensor)).sum())
            raise CheckpointError(f"{path}: weight {name!r} has {bad} non-finite values (NaN or "
                                  f"Inf); refusing to export a model that renders garbage")


def _same_scene(a, b) -> bool:
    close = lambda x, y: abs(float(x) - float(y)) <= 1e-4 * max(1.0, abs(float(x)))
    if a.kind != b.kind or not (close(a.near, b.near) and close(a.far, b.far)):
        return False
    if a.kind == "ndc":
        return all(close(a.ndc[k], b.ndc[k]) for k in ("focal", "near")) and \
            close(a.ndc["focal"] / a.ndc["width"], b.ndc["focal"] / b.ndc["width"])
    return close(a.pos_scale, b.pos_scale)


def load_held_out(spec: str, scene, max_views: int):
    """Test cameras and images of a dataset (its scene must be the checkpoint's)."""
    if max_views < 1:
        raise ValueError(f"--max-views must be >= 1, got {max_views}")
    from nerdf.train.held_out import held_out_views
    from nerdf.train.scene_spec import load_scene

    dataset = load_scene(spec, max_views=max_views).dataset
    held = held_out_views(dataset, spec, max_views)
    if not _same_scene(dataset.scene, scene):
        raise ValueError(f"{spec}: dataset scene ({dataset.scene.kind}, near {dataset.scene.near:g}, "
                         f"far {dataset.scene.far:g}) is not the checkpoint's ({scene.kind}, near "
                         f"{scene.near:g}, far {scene.far:g})")
    return held


def format_report(report: dict[str, Any]) -> str:
    """A few human-readable lines."""
    lines = [f"{PROG}: wrote {report['path']} ({report['size_mb']:.2f} MB, {report['head']} head, "
             f"{report['params'] / 1e6:.2f} M params, {report['flops_per_ray'] / 1e6:.2f} "
             f"MFLOP/ray, opset {report['opset']}, {report['exporter']})"]
    par = report["parity"]
    held = (f", held-out {par['held_out']['rgb_max_abs']:.2g} ({par['held_out']['rays']} rays, "
            f"worst view)" if "held_out" in par else "")
    lines.append(f"  parity ORT CPU vs PyTorch, rgb max abs: random {par['random']['rgb_max_abs']:.2g} "
                 f"({par['random']['rays']} rays){held}; tolerance {report['parity_tolerance']:g}")
    if report.get("density_lattice"):
        lines.append("  density: the vm tables baked into a lattice (--density-lattice off keeps "
                     "the compact tables)")
    audit = report["audit"]
    lines.append(f"  graph: {audit['nodes']} nodes, {audit['sin_cos']} Sin/Cos, "
                 f"{audit['shape_ops']} shape ops, float64: {'none' if not audit['float64'] else audit['float64']}")
    if "int8" in report:
        q = report["int8"]
        psnr = (f", PSNR loss {q['psnr_loss_db']:.3f} dB vs images" if q.get("psnr_loss_db") is not None
                else f", PSNR vs fp32 {q['psnr_vs_fp32_db']:.1f} dB" if q.get("psnr_vs_fp32_db") is not None
                else "")
        where = (f"{q['path']} ({q['size_mb']:.2f} MB, " if q.get("path")
                 else "measured, not written beside (")
        lines.append(f"  int8: {where}"
                     f"{'per-channel' if q['per_channel'] else 'per-tensor'}) rgb max abs "
                     f"{q['rgb_max_abs']:.2g}, mean {q['rgb_mean_abs']:.2g}{psnr}")
    if "tables" in report:
        t = report["tables"]
        tried = "; ".join(
            f"{fmt} {v['bytes_after'] / 1e6:.1f} MB, "
            + (f"loss {v['psnr_loss_db']:.3f} dB" if v["psnr_loss_db"] is not None
               else f"{v['psnr_vs_fp32_db']:.1f} dB vs fp32")
            for fmt, v in t["tried"].items())
        lines.append(f"  tables: {t['format']} ({t['rule']}; {tried})")
    if "triton" in report:
        lines.append(f"  triton: model repository entry {report['triton']} (config.pbtxt, "
                     f"1/model.onnx)")
    if "precision_choice" in report:
        c = report["precision_choice"]
        measured = (f", int8 {c['int8_speedup']:.2f}x fp32 on {c['cpu_model']} with "
                    f"{c['threads']} threads" if "int8_speedup" in c else "")
        lines.append(f"  precision: {c['chosen']} ({c['rule']}{measured})")
    if "fps" in report:
        f = report["fps"]
        parts = [f"ORT fp32 {f['fps_ort_fp32']:.2f} fps (x{f['speedup_ort_fp32_vs_torch']:.2f})"]
        if "fps_ort_int8" in f:
            parts.append(f"ORT int8 {f['fps_ort_int8']:.2f} fps (x{f['speedup_ort_int8_vs_torch']:.2f})")
        parts.append(f"PyTorch eager {f['fps_torch_eager']:.2f} fps")
        lines.append(f"  speed {f['frame']} on CPU: " + ", ".join(parts))
    return "\n".join(lines)


def _export(args: argparse.Namespace) -> int:
    from nerdf.export.onnx_export import export_student, export_teacher
    from nerdf.train.checkpoint import check_writable

    checkpoint = Path(args.checkpoint)
    out = Path(args.output) if args.output else _default_output(checkpoint)
    if out.suffix != ".onnx":
        raise ValueError(f"{out}: output name must end in .onnx")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out}: output folder {out.parent} does not exist")
    if not 13 <= args.opset <= 21:
        raise ValueError(f"--opset must be in 13..21, got {args.opset}")
    if out.resolve() == checkpoint.resolve():
        raise ValueError(f"{out}: output would overwrite the checkpoint")
    check_writable(out)  # an unwritable folder fails before the export's minutes of work
    if args.triton_name and not args.triton:
        raise ValueError("--triton-name goes with --triton REPO")
    if args.web:   # the download and the folder fail before the export's minutes of work
        from nerdf.export.web_bundle import check_folder, ort_web_tarball
        check_folder(Path(args.web))
        ort_web_tarball()
    module, kind = load_exportable(checkpoint)
    check_finite_weights(module, checkpoint)
    if args.density_lattice == "on":
        from nerdf.train.teacher_features import has_vm_density
        if kind != "student" or not has_vm_density(module):
            raise ValueError(f"{checkpoint}: --density-lattice on needs a vm student (nerdf-train "
                             f"student --grid vm) whose density is still its VM tables")
    lattice = {"density_lattice": args.density_lattice} if kind == "student" else {}
    if hasattr(getattr(module, "grid", None), "export_gridsample"):
        module.grid.export_gridsample = args.plane_lookup == "gridsample"
    held_out = load_held_out(args.data, module.scene, args.max_views) if args.data else None
    export = export_student if kind == "student" else export_teacher
    try:
        report = export(module, out, opset=args.opset, int8=args.int8, held_out_rays=held_out,
                        bench=not args.no_bench, exporter=args.exporter,
                        precision=args.precision, tables=args.tables, **lattice)
    except OSError as err:  # full disk, size limit: the exporter's own message names a temp file
        raise OSError(f"{out}: cannot write the model ({err.strerror or err}); nothing was "
                      f"written") from None
    if args.triton:
        from nerdf.export.triton import write_repository
        folder = write_repository(out, args.triton, args.triton_name,
                                  "KIND_GPU" if args.triton_kind == "gpu" else "KIND_CPU")
        report["triton"] = str(folder)
    text = None
    if args.web:
        from nerdf.export import web_bundle
        report["web"] = web_bundle.write_bundle(out, args.web)
        text = web_bundle.format_report(report["web"])
    emit(json.dumps(report, indent=1) if args.json else
         "\n".join(filter(None, [format_report(report), text])))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of nerdf-export; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # argparse: --help (0) or a usage error (2)
        return int(stop.code or 0)
    return run_command(PROG, lambda: _export(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
