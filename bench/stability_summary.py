"""What a stability suite's runs add up to: per case and method the mean and standard deviation
over seeds (held-out PSNR, SSIM, region PSNRs, the extrapolation curve), the pose risk at which
each method has lost FAIL_DB, the seed study of training stability, and where each method fails,
in plain sentences.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from nerdf.bench.stability_cases import METHOD_ORDER, REGIONS

FAIL_DB = 3.0                       # a drop this large (dB) counts as "fails"
TEACHER_GAP_DB = 1.0                # a student this far below its own teacher did not distil it


def _mean_std(values: list[float]) -> dict[str, Any]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)}


def view_mean(rows: list[dict], key: str, region: str | None = None) -> float | None:
    """The mean of ``key`` (or of the PSNR inside ``region``) over one run's scored views, the
    non-finite left out; None when none is."""
    vals = [(r.get("regions", {}).get(region) if region else r.get(key)) for r in rows]
    vals = [x for x in vals if x is not None and math.isfinite(x)]
    return float(np.mean(vals)) if vals else None


def summarise(runs: list[dict], factors: list[float]) -> dict[str, Any]:
    """Per case and method: mean/std over seeds of held-out PSNR, SSIM, region PSNRs and the
    extrapolation curve (PSNR, drop against factor 0, mean pose_risk per factor)."""
    out: dict[str, Any] = {}
    for case in dict.fromkeys(r["case"] for r in runs):
        mine = [r for r in runs if r["case"] == case]
        methods = [m for m in METHOD_ORDER if any(m in r["eval"] for r in mine)]
        summary: dict[str, Any] = {"seeds": len(mine), "n_train": mine[0]["n_train"], "methods": {}}
        for m in methods:
            summary["methods"][m] = _method_summary([r["eval"][m] for r in mine if m in r["eval"]],
                                                    factors)
        out[case] = summary
    return out


def _method_summary(evs: list[dict], factors: list[float]) -> dict[str, Any]:
    """One method of one case over its seeds (``evs``: each seed's scored view groups)."""
    test = [e["test"] for e in evs]
    entry: dict[str, Any] = {
        "psnr": _mean_std([view_mean(t, "psnr") for t in test]),
        "ssim": _mean_std([view_mean(t, "ssim") for t in test]),
        "regions": {g: _mean_std([view_mean(t, "", g) for t in test]) for g in REGIONS
                    if any(view_mean(t, "", g) is not None for t in test)},
        "non_finite_views": sum(not row["finite"] for e in evs for rows in e.values()
                                for row in rows),
    }
    if all("extrapolation" in e for e in evs) and evs:
        entry["extrapolation"] = _extrapolation_curve([e["extrapolation"] for e in evs], factors)
    return entry


def _extrapolation_curve(seeds: list[list[dict]], factors: list[float]) -> list[dict[str, Any]]:
    """Per factor, over seeds: PSNR, its drop against the first factor's (the mean pose) and the
    cameras' pose_risk."""
    curve = []
    for f in factors:
        per_seed = [[row for row in rows if row["factor"] == f] for rows in seeds]
        base = [[row for row in rows if row["factor"] == factors[0]] for rows in seeds]
        drops = [(view_mean(b, "psnr") - view_mean(p, "psnr"))
                 if view_mean(b, "psnr") is not None
                 and view_mean(p, "psnr") is not None else None
                 for b, p in zip(base, per_seed)]
        curve.append({"factor": f,
                      "psnr": _mean_std([view_mean(p, "psnr") for p in per_seed]),
                      "drop_db": _mean_std(drops),
                      "pose_risk": _mean_std([view_mean(p, "pose_risk") for p in per_seed])})
    return curve


def risk_at_drop(curve: list[dict], drop_db: float = FAIL_DB) -> dict[str, Any]:
    """The pose_risk at which the mean PSNR drop first reaches drop_db, by linear interpolation
    between neighbouring factors of an extrapolation curve; None (with the largest drop seen)
    when it never does."""
    pts = [(c["pose_risk"]["mean"], c["drop_db"]["mean"], c["factor"]) for c in curve
           if c["pose_risk"]["mean"] is not None and c["drop_db"]["mean"] is not None]
    for (r0, d0, f0), (r1, d1, f1) in zip(pts, pts[1:]):
        if d0 < drop_db <= d1:
            w = (drop_db - d0) / (d1 - d0)
            return {"pose_risk": r0 + w * (r1 - r0), "factor": f0 + w * (f1 - f0)}
    if pts and pts[0][1] >= drop_db:
        return {"pose_risk": pts[0][0], "factor": pts[0][2]}
    return {"pose_risk": None, "factor": None,
            "max_drop_db": max((p[1] for p in pts), default=None),
            "at_risk": pts[-1][0] if pts else None}


def training_stability(runs: list[dict]) -> dict[str, Any]:
    """Seed study: how many training runs of each kind finished with a finite loss."""
    out: dict[str, Any] = {}
    for r in runs:
        for kind, t in r["training"].items():
            e = out.setdefault(kind, {"runs": 0, "finite": 0, "failed": []})
            e["runs"] += 1
            if t.get("status") == "ok" and t.get("finite"):
                e["finite"] += 1
            else:
                e["failed"].append(f"{r['case']} seed {r['seed']}: {t.get('status')}")
    return out


def failures(summary: dict, calibration: dict) -> list[str]:
    """Plain sentences: where each method loses FAIL_DB or more (against its own forward-scene
    figure, inside the hard regions, with extrapolation) or, for a student, TEACHER_GAP_DB against
    the teacher it was distilled from, and by how much."""
    lines = []
    base = summary.get("forward", {}).get("methods", {})
    for m in METHOD_ORDER:
        if m not in base or base[m]["psnr"]["mean"] is None:
            continue
        ref = base[m]["psnr"]["mean"]
        found = _failures_of(m, ref, base[m], summary, calibration.get(m, {}))
        lines.append(f"- **{m}** (forward {ref:.2f} dB) fails at: " +
                     ("; ".join(found) if found else f"nothing measured here loses {FAIL_DB:g} dB"))
    return lines


def _failures_of(m: str, ref: float, forward: dict, summary: dict, cal: dict) -> list[str]:
    """Where method ``m`` (``ref`` dB on the forward case, ``forward`` its entry there) fails:
    the other cases, the regions, extrapolation (``cal``: its risk_at_drop), its teacher's gap
    and renders with NaN/Inf, in that order."""
    found = []
    for case, s in summary.items():
        e = s["methods"].get(m)
        if case == "forward" or not e or e["psnr"]["mean"] is None:
            continue
        drop = ref - e["psnr"]["mean"]
        if drop >= FAIL_DB:
            found.append(f"{case} ({e['psnr']['mean']:.2f} dB, -{drop:.1f} dB against forward)")
    for g, v in forward["regions"].items():
        if v["mean"] is not None and ref - v["mean"] >= FAIL_DB:
            found.append(f"{g} regions ({v['mean']:.2f} dB, -{ref - v['mean']:.1f} dB "
                         "against its whole image)")
    if cal.get("factor") is not None:
        found.append(f"extrapolation beyond {cal['factor']:.2f}x the training spread "
                     f"(pose_risk {cal['pose_risk']:.2f}: -{FAIL_DB:g} dB against the mean pose)")
    if m != "teacher":
        for case, s in summary.items():
            e, t = s["methods"].get(m), s["methods"].get("teacher")
            if e and t and e["psnr"]["mean"] is not None and t["psnr"]["mean"] is not None \
                    and t["psnr"]["mean"] - e["psnr"]["mean"] >= TEACHER_GAP_DB:
                found.append(f"distilling {case} ({t['psnr']['mean'] - e['psnr']['mean']:.1f}"
                             " dB below its teacher)")
    n_bad = sum(s["methods"].get(m, {}).get("non_finite_views", 0) for s in summary.values())
    if n_bad:
        found.append(f"{n_bad} renders with NaN/Inf")
    return found
