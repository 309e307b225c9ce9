"""The stability suite's report: stability.md (settings, where each method fails, the cases,
regions, view extrapolation, precision, the seed study) and the charts extrapolation.png,
sparse.png and regions.png, all from the result dict bench/stability.py writes to stability.json.
"""

from __future__ import annotations

from pathlib import Path

from nerdf.bench.stability_cases import METHOD_ORDER, REGIONS, STUDENTS
from nerdf.bench.tables import markdown_table
from nerdf.runtime.files import atomic_write, write_text_atomic


def _ms(v: dict | None, spec: str = ".2f") -> str:
    """"mean ± std" of a summary figure (the mean alone over one seed; "-" without one)."""
    if not v or v.get("mean") is None:
        return "-"
    return f"{v['mean']:{spec}} ± {v['std']:{spec}}" if v["n"] > 1 else f"{v['mean']:{spec}}"


def fmt_value(v, spec: str = ".2f") -> str:
    """``v`` formatted, "-" for None."""
    return "-" if v is None else format(v, spec)


# --------------------------------------------------------------------------- stability.md


def write_markdown(path: Path, result: dict) -> None:
    """stability.md: one section after another, as the result holds them."""
    lines = [*_intro(result), "", "## Where each method fails", "", *result["failures"], "",
             *_cases_section(result["summary"]), "", *_regions_section(result["summary"]),
             *_extrapolation_section(result), "", *_precision_section(result), "",
             *_training_section(result), "", "Charts: extrapolation.png, sparse.png, regions.png.",
             ""]
    write_text_atomic(path, "\n".join(lines))


def _intro(result: dict) -> list[str]:
    """The title, the command and what every figure is (seeds, model sizes, budgets)."""
    st, t = result["settings"], result["settings"]["teacher"]
    return ["# nerdf-bench --suite stability", "", f"`{result['command']}`", "",
            f"Each figure: mean ± std over {st['seeds']} seeds (PSNR dB on held-out views unless "
            f"said). Teacher: NeRF {t['depth']}x{t['width']}, {t['n_coarse']}+{t['n_fine']} "
            f"samples, {st['teacher_steps']} steps of {st['teacher_batch']} rays; students "
            f"D{st['student'][0]} W{st['student'][1]} (NeRDF K {st['student'][2]}), "
            f"{st['steps']} distillation steps of {st['batch']} rays; \"(exact teacher)\": "
            f"distilled from the analytic field instead; {result['seconds']:.0f} s in this "
            "invocation (runs kept by --resume not counted)."]


def _cases_section(s: dict) -> list[str]:
    rows = [[case, e["n_train"], *(_ms(e["methods"].get(m, {}).get("psnr")) for m in METHOD_ORDER)]
            for case, e in s.items()]
    return ["## Cases", "", *markdown_table(["case", "train views", *METHOD_ORDER], rows)]


def _regions_section(s: dict) -> list[str]:
    rows = [[m, _ms(e["psnr"]), *(_ms(e["regions"].get(g)) for g in REGIONS)]
            for m, e in s.get("forward", {}).get("methods", {}).items()]
    return ["## Regions (built-in forward scene, PSNR inside each mask)", "",
            *markdown_table(["method", "whole", *REGIONS], rows)]


def _extrapolation_section(result: dict) -> list[str]:
    """PSNR against the pose displacement factor and the pose-risk calibration (forward case);
    nothing when no method was scored on extrapolated cameras."""
    fwd = result["summary"].get("forward", {}).get("methods", {})
    curves = {m: e["extrapolation"] for m, e in fwd.items() if "extrapolation" in e}
    if not curves:
        return []
    first = next(iter(curves.values()))
    rows = [["pose_risk", *(_ms(c["pose_risk"]) for c in first)]]
    rows += [[m, *(_ms(c["psnr"]) for c in curve)] for m, curve in curves.items()]
    lines = ["", "## View extrapolation (forward scene, ground truth exact)", "",
             "PSNR at cameras moved to each multiple of the training pose spread "
             "(pose_risk: the runtime's score of those cameras).", "",
             *markdown_table(["method", *(f"{c['factor']:g}x" for c in first)], rows),
             "", "Pose-risk calibration (PSNR drop of 3 dB against the mean pose):", ""]
    for m, c in result["calibration"].items():
        lines.append(f"- {m}: " + (f"pose_risk {c['pose_risk']:.2f} ({c['factor']:.2f}x the "
                                   "spread)" if c.get("pose_risk") is not None else
                                   f"not reached (largest drop {fmt_value(c.get('max_drop_db'))} dB "
                                   f"at pose_risk {fmt_value(c.get('at_risk'))})"))
    return lines


def _precision_section(result: dict) -> list[str]:
    """int8 against fp32 of each student in each case, and the fp16 status."""
    lines = ["## Precision", ""]
    for case, e in result["summary"].items():
        for st in STUDENTS:
            a, b = e["methods"].get(st, {}).get("psnr"), e["methods"].get(f"{st} int8", {}).get("psnr")
            if a and b and a["mean"] is not None and b["mean"] is not None:
                lines.append(f"- {case}: {st} int8 - fp32 = {b['mean'] - a['mean']:+.3f} dB")
    lines.append(f"- fp16 on a GPU provider: {result['gpu_fp16']}")
    return lines


def _training_section(result: dict) -> list[str]:
    lines = ["## Training stability (seed study)", ""]
    for kind, t in result["training_stability"].items():
        lines.append(f"- {kind}: {t['finite']}/{t['runs']} runs finished with a finite loss"
                     + (f"; failed: {'; '.join(t['failed'])}" if t["failed"] else ""))
    lines.append(f"- renders with NaN/Inf: {result['non_finite_views']}")
    return lines


# --------------------------------------------------------------------------- charts


def write_charts(out: Path, result: dict) -> list[str]:
    """extrapolation.png, sparse.png, regions.png (those with data). Returns the names written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, written = result["summary"], []
    fwd = s.get("forward", {}).get("methods", {})
    charts = (("extrapolation.png", _extrapolation_chart, fwd), ("sparse.png", _sparse_chart, s),
              ("regions.png", _regions_chart, fwd))
    for name, draw, data in charts:
        fig = draw(plt, data)
        if fig is None:              # nothing to draw
            continue
        atomic_write(out / name, lambda tmp: fig.savefig(tmp, format="png", dpi=110,
                                                         bbox_inches="tight"), suffix=".png")
        plt.close(fig)
        written.append(name)
    return written


def _extrapolation_chart(plt, fwd: dict):
    """PSNR against the camera offset, per method (the forward case); None without a curve."""
    if not any("extrapolation" in e for e in fwd.values()):
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for m, e in fwd.items():
        if "extrapolation" not in e:
            continue
        c = [p for p in e["extrapolation"] if p["psnr"]["mean"] is not None]
        ax.errorbar([p["factor"] for p in c], [p["psnr"]["mean"] for p in c],
                    yerr=[p["psnr"]["std"] for p in c], marker="o", capsize=3, label=m)
    return _labelled(fig, ax, "camera offset / training pose spread", "PSNR (dB)",
                     "View extrapolation (built-in forward scene)")


def _labelled(fig, ax, xlabel: str, ylabel: str, title: str):
    """The PSNR curves' axes labelled, gridded and with a legend; returns ``fig``."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def _sparse_chart(plt, s: dict):
    """Held-out PSNR against the training views (forward and the sparse cases); None with fewer
    than two such cases."""
    sparse = sorted(((e["n_train"], c) for c, e in s.items()
                     if c.startswith("sparse-") or c == "forward"), key=lambda t: t[0])
    if len(sparse) <= 1:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in METHOD_ORDER:
        pts = [(n, s[c]["methods"][m]["psnr"]) for n, c in sparse
               if m in s[c]["methods"] and s[c]["methods"][m]["psnr"]["mean"] is not None]
        if pts:
            ax.errorbar([p[0] for p in pts], [p[1]["mean"] for p in pts],
                        yerr=[p[1]["std"] for p in pts], marker="o", capsize=3, label=m)
    ax.set_xscale("log")
    return _labelled(fig, ax, "training views", "held-out PSNR (dB)",
                     "Sparse training views (teacher, then students)")


def _regions_chart(plt, fwd: dict):
    """Bars of the PSNR inside each region, per method (the forward case); None without regions."""
    if not (fwd and any(e["regions"] for e in fwd.values())):
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    groups = ["whole", *REGIONS]
    names = list(fwd)
    width = 0.8 / max(len(names), 1)
    for i, m in enumerate(names):
        vals = [fwd[m]["psnr"]] + [fwd[m]["regions"].get(g) for g in REGIONS]
        ax.bar([j + i * width for j in range(len(groups))],
               [v["mean"] if v and v["mean"] is not None else 0.0 for v in vals], width,
               yerr=[v["std"] if v and v["std"] is not None else 0.0 for v in vals],
               label=m, capsize=2)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(groups))], groups)
    ax.set_ylabel("PSNR (dB)")
    ax.set_title("Inside the hard regions (built-in forward scene)")
    ax.legend(fontsize=8)
    return fig
