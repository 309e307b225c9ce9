"""A sweep's outputs: bench.md (tables), psnr_vs_fps.png (the chart) and the JSON encoder they
share."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nerdf.bench.methods import (
    NELF_PLANES_NAME,
    NELF_VM_NAME,
    NERDF_PLANES_NAME,
    NERDF_VM_NAME,
    PAPER_METHODS,
    RATIO_KEYS,
    RIGHT_SIZE_TOL_DB,
    is_ok,
)
from nerdf.bench.tables import markdown_table
from nerdf.runtime.files import atomic_write, write_text_atomic

# --------------------------------------------------------------------------- outputs


def fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def _int(v) -> str:
    return "-" if v is None else f"{int(v):,}"


def write_markdown(path: Path, result: dict) -> None:
    """bench.md: how the figures were measured, then one section per part of the result."""
    lines = [f"# nerdf-bench: {result['scene']}", "", f"Command: `{result['command']}`", "",
             _conditions(result), "",
             "## Speed against accuracy", "", *_points_table(result),
             "", "## Right-sized model", "", *_right_sized(result),
             "", f"## Stage breakdown ({(result.get('stages') or {}).get('model', '-')}, "
                 f"onnxruntime profiler)", "", *_stages(result.get("stages") or {}),
             "", "## Precision and providers", "", *_precision(result),
             "", "## Ratios", "", *_ratios(result),
             "", "### Planes against the paper's encoding at equal size", "",
             *_planes(result.get("planes_vs_paper") or []),
             "", "## The frontier", "", *_frontier(result.get("frontier") or []), ""]
    write_text_atomic(path, "\n".join(lines))


def _conditions(result: dict) -> str:
    s = result["settings"]
    w, h = s["size"]
    return (f"FPS: onnxruntime {result['machine']['onnxruntime']} CPU, {w}x{h} frames, "
            f"{s['threads']} threads, best of {s['repeats']}, mean of {s['fps_frames']} held-out "
            f"camera(s) resized to {w}x{h} (model time on the frame's rays; ray generation "
            f"excluded). PSNR/SSIM: {result['eval']['views']} held-out view(s) at "
            f"{result['eval']['size']}, rendered through onnxruntime. Distillation budget per "
            f"model: {result['budget']}. Load average at start/end: "
            f"{result['machine']['load_start']} / {result['machine']['load_end']}.")


def _points_table(result: dict) -> list[str]:
    right = result.get("right_sized") or {}
    rows = []
    for p in result["points"]:
        note = [] if p["status"] == "ok" else [p["status"]]
        if p["method"] == "NeRDF" and p["size"] == right.get("size"):
            note.insert(0, "**right-sized**")
        if p.get("timing", {}).get("extrapolated"):
            note.append(f"timed on {p['timing']['rays_timed']} rays, extrapolated")
        rows.append([p["method"], p["size"], fmt(p["depth"], "d"), fmt(p["width"], "d"),
                     fmt(p["K"], "d"), _int(p["params"]), fmt(p["mb"], ".2f"),
                     _int(p["flops_per_ray"]), fmt(p["psnr"], ".2f"), fmt(p["ssim"], ".3f"),
                     fmt(p["fps"], ".3g"), p.get("encoding") or "-",
                     "; ".join(note).replace("|", "/")])
    return markdown_table(["method", "size", "depth", "width", "K", "params", "MB", "FLOPs/ray",
                           "PSNR", "SSIM", "FPS", "encoding", "note"], rows)


def _right_sized(result: dict) -> list[str]:
    right = result.get("right_sized") or {}
    if not right:
        return ["No NeRDF point was measured."]
    lines = [f"Cheapest NeRDF within {RIGHT_SIZE_TOL_DB} dB of the best NeRDF: "
             f"**{right['size']}** ({fmt(right['psnr'], '.2f')} dB, "
             f"{_int(right['flops_per_ray'])} FLOPs/ray, {fmt(right['fps'], '.3g')} FPS)."]
    ref = result.get("reference_point") or {}
    if ref and is_ok(ref):
        lines.append(f"Against the reference {ref['size']}: "
                     f"{ref['flops_per_ray'] / right['flops_per_ray']:.2f}x fewer FLOPs, "
                     f"{fmt(right['fps'] / ref['fps'], '.2f')}x the FPS, "
                     f"{fmt(right['psnr'] - ref['psnr'], '+.2f')} dB.")
    return lines


def _stages(st: dict) -> list[str]:
    if not st.get("stages"):
        return [f"Not measured: {st.get('status', 'no reference model')}."]
    c = st["ceiling"]
    return [*markdown_table(["stage", "ms per frame", "share of kernel time"],
                            [[name, fmt(st["stages"][name]["ms"], ".2f"),
                              fmt(st["stages"][name]["share"], ".1%")]
                             for name in ("encoding", "mlp", "rendering", "other")]),
            "", f"Rule: {st['rule']}.", "",
            f"Kernels cover {fmt(st['kernel_vs_wall'], '.1%')} of the profiled frame's wall "
            f"time ({fmt(st['wall_ms'], '.1f')} ms, {st['rays']} rays, chunk {st['chunk']}).",
            f"FLOPs per ray: {_int(st.get('flops_per_ray'))} (MLP from the graph: "
            f"{_int(st['mlp_flops_per_ray'])}). MLP achieved "
            f"{fmt(st['mlp_gflops'], '.1f')} GFLOP/s; fp32 GEMM ceiling "
            f"[{c['rows']}, {c['width']}] x [{c['width']}, {c['width']}]: onnxruntime MatMul "
            f"{fmt(c['ort_matmul_gflops'], '.1f')} GFLOP/s, numpy "
            f"{fmt(c['numpy_gflops'], '.1f')} GFLOP/s (the ceiling used is onnxruntime's).",
            f"Same rays: onnxruntime {fmt(st.get('ort_seconds'), '.3f')} s, PyTorch eager "
            f"{fmt(st.get('torch_eager_seconds'), '.3f')} s."]


def _precision(result: dict) -> list[str]:
    lines = []
    for name, v in result["precision"].items():
        if v.get("fps"):
            lines.append(f"- {name}: {fmt(v['fps'], '.3g')} FPS against fp32 "
                         f"{fmt(v.get('fps_fp32'), '.3g')} FPS; PSNR {fmt(v['psnr'], '.2f')} dB "
                         f"against fp32 {fmt(v.get('psnr_fp32'), '.2f')} dB ({v['model']}).")
        else:
            lines.append(f"- {name}: {v.get('status', 'not measured')}.")
    return lines


def _ratios(result: dict) -> list[str]:
    return markdown_table(["ratio", "value", "how"],
                          [[k, fmt(result["ratios"][k], ".3g"),
                            result["ratio_notes"][k].replace("|", "/")] for k in RATIO_KEYS])


def _planes(pairs: list[dict]) -> list[str]:
    if not pairs:
        return ["Not measured (--no-planes, or no planes student was exported beside its "
                "baseline)."]
    return markdown_table(
        ["planes", "paper", "size", "PSNR planes", "PSNR paper", "gain dB", "FPS planes",
         "FPS paper", "FPS ratio", "params ratio", "MB ratio", "FLOPs ratio"],
        [[c["method"], c["baseline"], c["size"], fmt(c["psnr"], ".2f"),
          fmt(c["psnr_baseline"], ".2f"), fmt(c["psnr_gain_db"], "+.2f"), fmt(c["fps"], ".3g"),
          fmt(c["fps_baseline"], ".3g"), fmt(c["fps_ratio"], ".2f"), fmt(c["params_ratio"], ".2f"),
          fmt(c["mb_ratio"], ".2f"), fmt(c["flops_ratio"], ".2f")] for c in pairs])


def _frontier(front: list[dict]) -> list[str]:
    if not front:
        return ["No configuration was measured."]
    return ["The configurations no other one beats in both FPS and held-out PSNR (every student, "
            "frame model and precision; teachers left out), by increasing FPS: the dashed line "
            "of psnr_vs_fps.png.", "", *markdown_table(
                ["method", "size", "PSNR", "FPS", "encoding"],
                [[c["method"], c["size"], fmt(c["psnr"], ".2f"), fmt(c["fps"], ".3g"),
                  c.get("encoding") or "-"] for c in front])]


def pareto_front(pts: list[dict]) -> list[dict]:
    """Points no other point beats in both FPS and PSNR, by increasing FPS."""
    front = [p for p in pts if not any(q["fps"] >= p["fps"] and q["psnr"] > p["psnr"]
                                       or q["fps"] > p["fps"] and q["psnr"] >= p["psnr"]
                                       for q in pts)]
    return sorted(front, key=lambda p: p["fps"])


PLOT_STYLES: dict[str, tuple[str, str]] = {   # method -> (colour, marker), one each
    "NeRDF": ("tab:blue", "o"), "NeLF": ("tab:orange", "s"),
    NERDF_PLANES_NAME: ("tab:cyan", "h"), NELF_PLANES_NAME: ("tab:pink", "X"),
    NERDF_VM_NAME: ("tab:red", "p"), NELF_VM_NAME: ("goldenrod", "d"),
    "NeRF teacher": ("tab:green", "^"), "grid teacher": ("tab:olive", "v"),
    "NeRDF int8": ("tab:purple", "D"), "NeRDF OpenVINO": ("tab:brown", "P")}
_SPARE_STYLES = (("tab:gray", "x"), ("black", "+"), ("tab:gray", "1"), ("black", "*"))

# Where a point's label may go, tried in order: (dx, dy) in points from the point, horizontal and
# vertical alignment of the text; the last ones are farther out, with a leader line.
_LABEL_SLOTS = [(dx, dy, ha, va) for dx, dy, ha, va in (
    (5, 3, "left", "bottom"), (5, -3, "left", "top"), (-5, 3, "right", "bottom"),
    (-5, -3, "right", "top"), (0, 7, "center", "bottom"), (0, -7, "center", "top"),
    (9, 0, "left", "center"), (-9, 0, "right", "center"))] + [
    (dx, dy, ha, va) for r in (16, 26) for dx, dy, ha, va in (
        (r, r, "left", "bottom"), (r, -r, "left", "top"), (-r, r, "right", "bottom"),
        (-r, -r, "right", "top"), (0, r + 4, "center", "bottom"), (0, -r - 4, "center", "top"))]


def plot_styles(methods: list[str]) -> dict[str, tuple[str, str]]:
    """(colour, marker) of each method: PLOT_STYLES, then spare ones no other method uses."""
    spare = [st for st in _SPARE_STYLES if st not in PLOT_STYLES.values()]
    out = {}
    for m in methods:
        out[m] = PLOT_STYLES[m] if m in PLOT_STYLES else (spare.pop(0) if spare else
                                                          ("tab:gray", f"${len(out)}$"))
    return out


def _place_labels(fig, ax, items: list[tuple[str, float, float, str]],
                  markers: list[tuple[float, ...]] | None = None, marker_pt: float = 4.0
                  ) -> list[tuple[str, tuple[float, float, float, float]]]:
    """Annotate (text, x, y, colour) items so that no two labels overlap, no label covers a
    marker and every label stays inside the axes: each takes the first free slot of _LABEL_SLOTS
    (the far ones with a leader line); one with no free slot is left out (the table names every
    point). ``markers``: (x, y) or (x, y, radius in points) of every marker (default: the items',
    radius ``marker_pt``). Call after the axes' limits are final. Returns (text, display bbox x0, y0, x1, y1)
    of each label placed."""
    from matplotlib.text import Text
    from matplotlib.transforms import Bbox

    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    inside = ax.get_window_extent(renderer)
    taken = []
    for m in (markers if markers is not None else [i[1:3] for i in items]):
        px, py = ax.transData.transform(m[:2])
        r = (m[2] if len(m) > 2 else marker_pt) * fig.dpi / 72.0
        taken.append(Bbox.from_extents(px - r, py - r, px + r, py + r))
    placed = []
    for text, x, y, colour in items:
        for dx, dy, ha, va in _LABEL_SLOTS:
            far = max(abs(dx), abs(dy)) > 10
            ann = ax.annotate(text, (x, y), xytext=(dx, dy), textcoords="offset points", ha=ha,
                              va=va, fontsize=7, color=colour, zorder=5,
                              arrowprops={"arrowstyle": "-", "color": colour, "lw": 0.6,
                                          "alpha": 0.7} if far else None)
            ann.get_window_extent(renderer)           # positions the text
            box = Text.get_window_extent(ann, renderer).padded(1.0)
            free = (inside.x0 <= box.x0 and box.x1 <= inside.x1 and inside.y0 <= box.y0
                    and box.y1 <= inside.y1 and not any(box.overlaps(b) for b in taken))
            if free:
                taken.append(box)
                placed.append((text, (box.x0, box.y0, box.x1, box.y1)))
                break
            ann.remove()
    return placed


def write_plot(path: Path, result: dict) -> list[tuple[str, tuple[float, float, float, float]]]:
    """PSNR against log FPS, one curve (Pareto front line + all points) per method and the
    frontier over every configuration (dashed), each method
    its own colour and marker, the legend outside the axes and the curve points labelled with
    their size without overlaps (_place_labels). Returns the labels placed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5.5), dpi=120)
    points = [p for p in result["points"] if is_ok(p)]
    sweeps = {m["name"] for m in result.get("methods") or []} or {m.name for m in PAPER_METHODS}
    methods = list(dict.fromkeys(p["method"] for p in points))
    styles = plot_styles(methods)
    labels: list[tuple[str, float, float, str]] = []
    for method in methods:
        pts = [p for p in points if p["method"] == method]
        colour, marker = styles[method]
        ax.scatter([p["fps"] for p in pts], [p["psnr"] for p in pts], color=colour, marker=marker,
                   alpha=0.8, zorder=3)
        # A sweep's curve is its Pareto front (every size is still a dot); a method measured at
        # a few settings (the teacher's 64 and 64+128 samples) is one line through them all.
        sweep = method in sweeps and len(pts) > 2
        line = pareto_front(pts) if sweep else sorted(pts, key=lambda p: p["fps"])
        ax.plot([p["fps"] for p in line], [p["psnr"] for p in line], color=colour,
                marker=marker, label=f"{method} (line: Pareto front)" if sweep else method,
                zorder=2)
        labels += [(p["size"], p["fps"], p["psnr"], colour) for p in line]  # the curve only
    front = [p for p in pareto_front([p for p in points if "teacher" not in p["method"]])]
    if len(front) > 1:   # the frontier over every configuration, whatever its method
        ax.plot([p["fps"] for p in front], [p["psnr"] for p in front], color="black",
                linestyle="--", linewidth=2.2, alpha=0.45, zorder=1,
                label="frontier (every configuration)")
    right = result.get("right_sized")
    if right and is_ok(right):
        ax.scatter([right["fps"]], [right["psnr"]], s=320, marker="*", facecolors="none",
                   edgecolors="red", linewidths=1.8, zorder=4,
                   label=f"right-sized NeRDF {right['size']}")
    if not points:
        ax.text(0.5, 0.5, "no point was measured", transform=ax.transAxes, ha="center")
    ax.set_xscale("log")
    if points:  # room for the labels at the edges
        ax.margins(x=0.12, y=0.1)
    s = result["settings"]
    ax.set_xlabel(f"FPS (onnxruntime CPU, {s['size'][0]}x{s['size'][1]}, {s['threads']} threads; "
                  "log scale)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title(f"nerdf-bench: {result['scene']}")
    ax.grid(True, which="both", alpha=0.3)
    if points:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    markers = [(p["fps"], p["psnr"]) for p in points]
    if right and is_ok(right):
        markers.append((right["fps"], right["psnr"], 10.0))  # the star, s=320: about 10 pt
    placed = _place_labels(fig, ax, labels, markers)
    # the extension picks the format, so the temp file keeps it
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120), suffix=Path(path).suffix)
    plt.close(fig)
    return placed


def json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-able: {type(o).__name__}")
