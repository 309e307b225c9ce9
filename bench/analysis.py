"""What a sweep's points say: the right-sized model, NeRDF against NeLF at equal FPS, the planes
student against the paper's encoding at equal size, and the ratios bench.md reports."""

from __future__ import annotations

import math

import numpy as np

from nerdf.bench.methods import (
    EDGE_LOSS_DB,
    EDGE_REFERENCE,
    NERDF_PLANES_NAME,
    PAPER_DEFAULT,
    RATIO_KEYS,
    RIGHT_SIZE_TOL_DB,
    is_ok,
)
from nerdf.bench.report import fmt, pareto_front

# --------------------------------------------------------------------------- analysis


def frontier(points: list[dict]) -> list[dict]:
    """The measured configurations (students, frame models, precisions; not teachers) that no
    other beats in both FPS and PSNR, by increasing FPS: bench.json's "frontier"."""
    pts = [p for p in points if is_ok(p) and "teacher" not in p["method"]]
    return [{k: p.get(k) for k in ("method", "size", "psnr", "fps", "encoding", "onnx")}
            for p in pareto_front(pts)]


def right_sized(points: list[dict], tol_db: float = RIGHT_SIZE_TOL_DB) -> dict | None:
    """The cheapest NeRDF (FLOPs per ray; ties: higher PSNR) within tol_db of the best NeRDF."""
    cands = [p for p in points if p["method"] == "NeRDF" and is_ok(p)]
    if not cands:
        return None
    best = max(p["psnr"] for p in cands)
    near = [p for p in cands if p["psnr"] >= best - tol_db]
    return min(near, key=lambda p: (p["flops_per_ray"], -p["psnr"]))


def closest(points: list[dict], depth: int, width: int, k: int | None = None) -> dict | None:
    """The measured point closest in (depth, log width, K) to the given size."""
    cands = [p for p in points if is_ok(p)]
    if not cands:
        return None
    return min(cands, key=lambda p: (abs(math.log(p["width"] / width)) + abs(p["depth"] - depth) / 8
                                     + (abs((p["K"] or 0) - k) / 24 if k else 0.0)))


def nelf_at_fps(nelf: list[dict], fps: float) -> float | None:
    """NeLF PSNR interpolated at ``fps`` along its curve, linear in log FPS (None outside it)."""
    pts = sorted((math.log(p["fps"]), p["psnr"]) for p in nelf if is_ok(p))
    if len(pts) < 2 or not pts[0][0] <= math.log(fps) <= pts[-1][0]:
        return None
    xs, ys = zip(*pts)
    return float(np.interp(math.log(fps), xs, ys))


def nerdf_minus_nelf(point: dict, nelf: list[dict]) -> tuple[float | None, str]:
    """PSNR(NeRDF point) - PSNR(NeLF) at the point's FPS, interpolated; else at equal size."""
    at = nelf_at_fps(nelf, point["fps"])
    if at is not None:
        return point["psnr"] - at, (f"NeLF curve interpolated (linear in log FPS) at "
                                    f"{point['fps']:.3g} FPS, the FPS of NeRDF {point['size']}")
    same = [p for p in nelf if is_ok(p) and p["depth"] == point["depth"]
            and p["width"] == point["width"]]
    if same:
        return point["psnr"] - same[0]["psnr"], (
            f"equal size: the NeLF curve does not reach {point['fps']:.3g} FPS, so NeRDF "
            f"{point['size']} is compared with NeLF {same[0]['size']}")
    return None, f"no NeLF point at NeRDF {point['size']}'s FPS or size was measured"


def planes_vs_paper(points: list[dict]) -> list[dict]:
    """Each measured planes student against its baseline (same head, the paper's encoding) at the
    same depth, width and K: PSNR gain (dB, planes - paper) and FPS, params, MB and FLOPs ratios
    (planes / paper). Sizes without both points measured are left out."""
    out = []
    for p in points:
        if not p.get("baseline") or not is_ok(p):
            continue
        twin = next((q for q in points if q["method"] == p["baseline"] and is_ok(q)
                     and (q["depth"], q["width"], q["K"]) == (p["depth"], p["width"], p["K"])), None)
        if twin is None:
            continue
        ratio = lambda key: (p[key] / twin[key] if p.get(key) and twin.get(key) else None)
        out.append({"method": p["method"], "baseline": twin["method"], "size": p["size"],
                    "depth": p["depth"], "width": p["width"], "K": p["K"],
                    "psnr": p["psnr"], "psnr_baseline": twin["psnr"],
                    "psnr_gain_db": p["psnr"] - twin["psnr"],
                    "fps": p["fps"], "fps_baseline": twin["fps"], "fps_ratio": ratio("fps"),
                    "params_ratio": ratio("params"), "mb_ratio": ratio("mb"),
                    "flops_ratio": ratio("flops_per_ray")})
    return out


def compute_ratios(points: list[dict], stages: dict | None, precision: dict,
                   teacher_full: dict | None) -> tuple[dict, dict]:
    """The ratios of RATIO_KEYS (None where unmeasurable) and a note for each saying how or why
    not.

    Args:
        points: every measured row; stages: stage_breakdown of the reference NeRDF (or a dict
        with "status"); precision: {"int8": ..., "openvino": ...}; teacher_full: the NeRF
        teacher's 64+128 row.
    """
    r: dict[str, float | None] = {k: None for k in RATIO_KEYS}
    notes: dict[str, str] = {}
    for measured, how in (_stage_ratios(stages), _teacher_ratio(points, teacher_full),
                          _int8_ratios(precision), _nelf_ratio(points), _planes_ratios(points)):
        r.update(measured)
        notes.update(how)
    for k, v in r.items():
        if v is not None and not math.isfinite(v):
            r[k] = None
            notes[k] += " (not finite)"
    edge, edge_notes = edge_ratios(points)
    r.update(edge)
    notes.update(edge_notes)
    return r, notes


def _stage_ratios(stages: dict | None) -> tuple[dict, dict]:
    """(onnx_vs_torch_eager, overhead_share and mlp_vs_gemm_ceiling where the reference NeRDF was
    profiled, a note for each) from its stage breakdown."""
    r: dict[str, float] = {}
    notes: dict[str, str] = {}
    if stages and stages.get("onnx_vs_torch_eager"):
        r["onnx_vs_torch_eager"] = stages["onnx_vs_torch_eager"]
        notes["onnx_vs_torch_eager"] = (
            f"torch eager time / onnxruntime time for the same {stages['rays']} rays of one frame "
            f"of {stages['model']}, chunk {stages['chunk']}, same threads, best of "
            f"{stages['repeats']} (>1: the graph is faster)")
    else:
        notes["onnx_vs_torch_eager"] = "no reference NeRDF was profiled" + _why(stages)
    if stages and stages.get("stages"):
        sh = stages["stages"]
        r["overhead_share"] = (sh["encoding"]["share"] or 0.0) + (sh["rendering"]["share"] or 0.0)
        notes["overhead_share"] = ("(encoding + rendering) / summed kernel time in onnxruntime's "
                                   f"profile of one frame of {stages['model']}")
    else:
        notes["overhead_share"] = "no profile" + _why(stages)
    if stages and stages.get("mlp_vs_gemm_ceiling"):
        r["mlp_vs_gemm_ceiling"] = stages["mlp_vs_gemm_ceiling"]
        c = stages["ceiling"]
        notes["mlp_vs_gemm_ceiling"] = (
            f"MLP achieved {stages['mlp_gflops']:.1f} GFLOP/s (profiled MLP kernel time, graph "
            f"FLOPs) / onnxruntime MatMul [{c['rows']}, {c['width']}] x [{c['width']}, "
            f"{c['width']}] {c['ort_matmul_gflops']:.1f} GFLOP/s (numpy: "
            f"{c['numpy_gflops']:.1f})")
    else:
        notes["mlp_vs_gemm_ceiling"] = "no profile" + _why(stages)
    return r, notes


def _teacher_ratio(points: list[dict], teacher_full: dict | None) -> tuple[dict, dict]:
    """(nerdf_vs_teacher_speedup where both were measured, its note): the NeRDF point closest
    to the teacher's size against the NeRF teacher's 64+128 row."""
    r: dict[str, float] = {}
    notes: dict[str, str] = {}
    nerdf = [p for p in points if p["method"] == "NeRDF"]
    if teacher_full is not None and is_ok(teacher_full):
        twin = closest(nerdf, teacher_full["depth"], teacher_full["width"], PAPER_DEFAULT[2])
        if twin is not None:
            r["nerdf_vs_teacher_speedup"] = twin["fps"] / teacher_full["fps"]
            notes["nerdf_vs_teacher_speedup"] = (
                f"FPS of NeRDF {twin['size']} / FPS of the NeRF teacher D{teacher_full['depth']}-"
                f"W{teacher_full['width']} at {teacher_full['size']} samples, both onnxruntime "
                f"CPU, same frame and threads"
                + (" (teacher timed on a ray subset, extrapolated)"
                   if teacher_full.get("timing", {}).get("extrapolated") else ""))
        else:
            notes["nerdf_vs_teacher_speedup"] = "no NeRDF point was measured"
    else:
        notes["nerdf_vs_teacher_speedup"] = ("the NeRF teacher (64+128) was not measured"
                                             + (f": {teacher_full['status']}" if teacher_full else ""))
    return r, notes


def _int8_ratios(precision: dict) -> tuple[dict, dict]:
    """(int8_speedup and int8_psnr_loss where an int8 model was measured, a note for each)."""
    r: dict[str, float] = {}
    notes: dict[str, str] = {}
    int8 = precision.get("int8") or {}
    if int8.get("fps") and int8.get("fps_fp32"):
        r["int8_speedup"] = int8["fps"] / int8["fps_fp32"]
        r["int8_psnr_loss"] = int8["psnr_fp32"] - int8["psnr"]
        notes["int8_speedup"] = (f"FPS int8 / FPS fp32 of {int8['model']} (onnxruntime "
                                 "quantize_dynamic, MLP MatMuls int8), timed interleaved")
        notes["int8_psnr_loss"] = (f"held-out PSNR fp32 - int8 of {int8['model']}, both rendered "
                                   "through onnxruntime (positive: int8 is worse)")
    else:
        why = int8.get("status", "no int8 model was measured")
        notes["int8_speedup"] = notes["int8_psnr_loss"] = why
    return r, notes


def _nelf_ratio(points: list[dict]) -> tuple[dict, dict]:
    """(nerdf_minus_nelf_db_at_equal_fps of the right-sized NeRDF, its note)."""
    r: dict[str, float | None] = {}
    notes: dict[str, str] = {}
    target = right_sized(points)
    nelf = [p for p in points if p["method"] == "NeLF"]
    if target is not None:
        r["nerdf_minus_nelf_db_at_equal_fps"], how = nerdf_minus_nelf(target, nelf)
        notes["nerdf_minus_nelf_db_at_equal_fps"] = f"right-sized NeRDF {target['size']}: {how}"
    else:
        notes["nerdf_minus_nelf_db_at_equal_fps"] = "no NeRDF point was measured"
    return r, notes


def _planes_ratios(points: list[dict]) -> tuple[dict, dict]:
    """(planes_minus_paper_db_at_equal_size and planes_vs_paper_fps_at_equal_size at the measured
    size closest to the paper's, a note for each)."""
    r: dict[str, float | None] = {}
    notes: dict[str, str] = {}
    pairs = [c for c in planes_vs_paper(points) if c["method"] == NERDF_PLANES_NAME]
    if pairs:
        d, w, k = PAPER_DEFAULT
        c = min(pairs, key=lambda c: (abs(math.log(c["width"] / w)) + abs(c["depth"] - d) / 8
                                      + abs((c["K"] or 0) - k) / 24))
        r["planes_minus_paper_db_at_equal_size"] = c["psnr_gain_db"]
        r["planes_vs_paper_fps_at_equal_size"] = c["fps_ratio"]
        where = (f"{NERDF_PLANES_NAME} {c['size']} against {c['baseline']} {c['size']} (the "
                 f"paper's encoding), the measured size closest to the paper's D{d} W{w} K{k}")
        notes["planes_minus_paper_db_at_equal_size"] = (
            f"held-out PSNR {c['psnr']:.2f} - {c['psnr_baseline']:.2f} dB: {where}; every size "
            "in planes_vs_paper")
        notes["planes_vs_paper_fps_at_equal_size"] = (
            f"FPS {c['fps']:.3g} / {c['fps_baseline']:.3g}: {where} (params x"
            f"{fmt(c['params_ratio'], '.2f')}, FLOPs/ray x{fmt(c['flops_ratio'], '.2f')})")
    else:
        notes["planes_minus_paper_db_at_equal_size"] = notes["planes_vs_paper_fps_at_equal_size"] = (
            f"no {NERDF_PLANES_NAME} point with a NeRDF point of the same size was measured "
            "(--no-planes, or an export failed)")
    return r, notes


def _why(section: dict | None) -> str:
    """": STATUS" of a section that says why it was not measured, else ""."""
    return f": {section['status']}" if section and section.get("status") else ""


def edge_ratios(points: list[dict]) -> tuple[dict, dict]:
    """edge_fps: FPS of the fastest point within EDGE_LOSS_DB of the fp32 NeRDF D8-W256 (any
    K; else the deepest and widest fp32 NeRDF of the sweep); edge_psnr_loss_db: its PSNR below
    that reference. Teachers and other providers do not count."""
    nerdf = [p for p in points if p["method"] == "NeRDF" and p.get("status") == "ok"
             and p.get("psnr") is not None and p.get("fps")]
    none = ({"edge_fps": None, "edge_psnr_loss_db": None},
            {"edge_fps": "no fp32 NeRDF point", "edge_psnr_loss_db": "no fp32 NeRDF point"})
    if not nerdf:
        return none
    exact = [p for p in nerdf if (p["depth"], p["width"]) == EDGE_REFERENCE]
    ref = max(exact or nerdf, key=lambda p: (p["depth"] * p["width"], p["psnr"]))
    students = [p for p in points if p.get("status") == "ok" and p.get("fps")
                and p.get("psnr") is not None and "teacher" not in p["method"]
                and "OpenVINO" not in p["method"]]
    within = [p for p in students if p["psnr"] >= ref["psnr"] - EDGE_LOSS_DB]
    best = max(within, key=lambda p: p["fps"])
    what = f"{best['method']} {best['size']}"
    ref_name = f"NeRDF {ref['size']}" + ("" if exact else " (no D8-W256 in this sweep)")
    return ({"edge_fps": best["fps"], "edge_psnr_loss_db": ref["psnr"] - best["psnr"]},
            {"edge_fps": f"{what}: fastest within {EDGE_LOSS_DB} dB of {ref_name} fp32",
             "edge_psnr_loss_db": f"{what} below {ref_name} fp32"})
