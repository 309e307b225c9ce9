"""What a dataset holds, from its pose files and image headers only (no pixels decoded): the
``summary`` dict nerdf-data info prints (``format_summary``) or writes as JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nerdf.train.datasets import plan_dataset


def summary(path: str | Path, **kw) -> dict[str, Any]:
    """What a dataset holds, from its pose files and image headers only (no pixels decoded).

    Args:
        path, **kw: as for ``load_dataset``.
    Returns:
        a JSON-ready dict: format, root, builtin, n_views, n_train, n_val, n_test, width, height,
        kind, ndc (bool), ndc_params (dict or None), near, far, pos_scale, focal (fx), background,
        factor, has_depth, scale.
    """
    plan = plan_dataset(path, **kw)
    cam = plan.cameras[0]
    scene = plan.scene
    return {
        "format": plan.format,
        "root": str(plan.root),
        "builtin": bool(plan.info.get("builtin")),
        "n_views": len(plan.cameras),
        "n_train": len(plan.split.get("train", [])),
        "n_val": len(plan.split.get("val", [])),
        "n_test": len(plan.split.get("test", [])),
        "width": cam.width,
        "height": cam.height,
        "kind": scene.kind,
        "ndc": scene.kind == "ndc",
        "ndc_params": scene.ndc,
        "near": scene.near,
        "far": scene.far,
        "pos_scale": scene.pos_scale,
        "focal": cam.fx,
        "background": scene.background,
        "factor": plan.info.get("factor"),
        "has_depth": plan.depth_refs is not None,
        "scale": plan.scale,
    }


def format_summary(d: dict[str, Any]) -> str:
    """A few human-readable lines for a ``summary`` dict."""
    tag = " (built-in scene)" if d.get("builtin") else ""
    views = f"{d['n_views']} views: {d['n_train']} train"
    if d.get("n_val"):
        views += f", {d['n_val']} val"
    views += f", {d['n_test']} test"
    if d.get("ndc"):
        kind = (f"forward-facing (NDC, focal {d['ndc_params']['focal']:.2f} px); depth bounds "
                f"{d['near']:.3g} .. {d['far']:.3g}")
    else:
        kind = f"bounded: near {d['near']:.3g}, far {d['far']:.3g}, pos_scale {d['pos_scale']:.3g}"
    bg = ", ".join(f"{c:g}" for c in d["background"])
    lines = [
        f"{d['format']} dataset{tag}: {d.get('root', '')}",
        f"  {views}",
        f"  {d['width']}x{d['height']} px, focal {d['focal']:.2f} px"
        + (f", factor {d['factor']:g}" if d.get("factor") not in (None, 1) else ""),
        f"  {kind}",
        f"  background [{bg}]" + (", ground-truth depth" if d.get("has_depth") else ""),
    ]
    return "\n".join(lines)
