"""``nerdf-bench --ablations``: the paper's ablations (Tables 5, 6, 7) reproduced with our code.

Every variant is distilled from the same teacher with the same size, steps, batch and seed as
the others and scored on the same held-out views (PyTorch, float32), so each table isolates one
choice:

- Table 5, components: NeRDF (distribution head, OVS, VDC) against the rgb head (NeLF), NeRDF
  without online view sampling (training cameras' rays only) and NeRDF without the volume
  density constraint;
- Table 6: the number of Fourier frequencies K in {4, 8, 12, 16, 24};
- Table 7: which of origin, direction and on-the-path points the ray encoding holds.

Depth error (abs rel) is reported where the scene has exact depth (the built-in scenes).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

from nerdf.bench.tables import markdown_table

KS = (4, 8, 12, 16, 24)
ENCODINGS = {  # paper Table 7 rows
    "(a) direction + origin": "origin,direction",
    "(b) points": "points",
    "(c) points + direction": "direction,points",
    "(d) points + origin": "origin,points",
    "(e) points + direction + origin": "origin,direction,points",
}


def variants(base) -> list[dict[str, Any]]:
    """The ablation runs as dicts: table, name, student config, distillation overrides.

    Args:
        base: the StudentConfig every variant starts from (head fourier, K, full encoding).
    """
    full = dataclasses.replace(base, head="fourier", encoding="origin,direction,points")
    rows = [
        {"table": "5", "name": "NeRDF (distribution head + OVS + VDC)", "config": full, "train": {}},
        {"table": "5", "name": "NeLF (rgb head, + OVS)", "config":
            dataclasses.replace(full, head="rgb"), "train": {}},
        {"table": "5", "name": "NeRDF without OVS", "config": full, "train": {"ovs": False}},
        {"table": "5", "name": "NeRDF without VDC", "config": full, "train": {"vdc_weight": 0.0}},
    ]
    rows += [{"table": "6", "name": f"K = {k}", "config": dataclasses.replace(full, n_fourier=k),
              "train": {}} for k in KS]
    rows += [{"table": "7", "name": name, "config": dataclasses.replace(full, encoding=enc),
              "train": {}} for name, enc in ENCODINGS.items()]
    return rows


def _key(row: dict) -> tuple:
    return (dataclasses.astuple(row["config"]), tuple(sorted(row["train"].items())))


def run_ablations(base, distil: Callable[[Any, dict, Path], dict], models_dir: Path,
                  log: Callable[[str], None]) -> dict[str, Any]:
    """Distil every variant once (identical runs shared between tables) and collect the scores.

    Args:
        base: StudentConfig of the size under study.
        distil: ``distil(student_config, distill_overrides, checkpoint_path) -> metrics`` (the
            metrics dictionary of train.distill.distill).
    Returns:
        {"base": config dict, "rows": [{table, name, psnr, ssim, depth_abs_rel, steps, seconds,
         config}], "seconds"}
    """
    start = time.monotonic()
    done: dict[tuple, dict] = {}
    rows = []
    todo = variants(base)
    for i, row in enumerate(todo, 1):
        key = _key(row)
        if key not in done:
            log(f"[ablation {i}/{len(todo)}] table {row['table']}: {row['name']}")
            path = models_dir / f"ablation_{len(done):02d}.pt"
            done[key] = distil(row["config"], row["train"], path)
        m = done[key]
        held = m["held_out"]
        rows.append({"table": row["table"], "name": row["name"], "psnr": held.get("psnr"),
                     "ssim": held.get("ssim"), "depth_abs_rel": held.get("depth_abs_rel"),
                     "steps": m["steps"], "seconds": m["wall_seconds"],
                     "config": row["config"].to_dict(), "train": row["train"]})
    return {"base": dataclasses.asdict(base), "rows": rows,
            "seconds": round(time.monotonic() - start, 1)}


TABLE_TITLES = {"5": "Table 5: components (distribution head, OVS, VDC)",
                "6": "Table 6: number of Fourier frequencies K",
                "7": "Table 7: ray encoding components"}


def markdown(ablations: dict[str, Any]) -> list[str]:
    """Markdown lines: one table per paper table, PSNR difference against the full NeRDF."""
    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    rows = ablations["rows"]
    full = next((r for r in rows if r["table"] == "5" and r["name"].startswith("NeRDF (")), None)
    ref = full["psnr"] if full else None
    b = ablations["base"]
    lines = ["## Ablations", "",
             f"All at D={b['depth']} W={b['width']} (K={b['n_fourier']} unless varied), same "
             f"teacher, steps ({rows[0]['steps'] if rows else '-'}), batch and seed; held-out "
             f"PSNR / SSIM in PyTorch float32. Δ is against the full NeRDF.", ""]
    for table, title in TABLE_TITLES.items():
        cells = []
        for r in (r for r in rows if r["table"] == table):
            delta = r["psnr"] - ref if ref is not None and r["psnr"] is not None else None
            cells.append([r["name"], fmt(r["psnr"], ".2f"), fmt(delta, "+.2f"),
                          fmt(r["ssim"], ".3f"), fmt(r["depth_abs_rel"], ".3f")])
        lines += [f"### {title}", "",
                  *markdown_table(["variant", "PSNR dB", "Δ dB", "SSIM", "depth abs rel"], cells),
                  ""]
    return lines
