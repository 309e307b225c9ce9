"""What the stability suite runs: its cases (the scenarios), their budgets and the methods and
regions every case is scored on.

``stability_settings`` turns the command's options into StabilitySettings (full or --quick, every
option checked); ``suite_cases`` lists the cases those settings ask for. How a case is run is
bench/stability.py's, how it is scored bench/stability_views.py's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REGIONS = ("thin", "texture", "transparent", "edge")   # train/scenes.py: region_masks
STUDENTS = {"NeRDF": "fourier", "NeLF": "rgb"}          # method -> student head
METHOD_ORDER = ("teacher", "NeRDF", "NeLF", "NeRDF int8", "NeLF int8",
                "NeRDF (exact teacher)", "NeLF (exact teacher)")


class StabilityError(ValueError):
    """A suite option is invalid; the message names the option."""


@dataclass(frozen=True)
class Case:
    """One suite configuration. ``source`` is "builtin:<rig>" or a dataset folder."""

    name: str
    source: str
    n_train: int | None = None      # keep only this many training views (sparse cases)
    extrapolate: bool = False


@dataclass
class StabilitySettings:
    """The suite's budgets, resolved (stability_settings; full or --quick)."""

    quick: bool
    seeds: int
    scene_size: tuple[int, int]
    scene_views: int
    orbit_views: int
    sparse: list[int]              # training-view counts of the sparse cases
    factors: list[float]           # pose displacement factors of the extrapolation study
    teacher: dict[str, int]        # the NeRF teacher's size
    teacher_steps: int
    teacher_batch: int
    student: tuple[int, int, int]  # depth, width, K
    student_samples: int
    steps: int
    batch: int
    real: list[str]                # real captures (--real / DATA)
    factor: int                    # their image downscale factor
    directions: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples as lists), as stability.json and the journal record it."""
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}


def _floats(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise StabilityError(f"{option}: expected comma-separated numbers, got {text!r}") from None
    if not values or any(not math.isfinite(v) or v < 0 for v in values):
        raise StabilityError(f"{option}: expected non-negative numbers, got {text!r}")
    return sorted(set(values))


def stability_settings(args) -> StabilitySettings:
    """The suite's budgets (full or --quick), every option checked."""
    q = bool(args.quick)
    s = {
        "quick": q,
        "seeds": args.seeds if args.seeds is not None else (2 if q else 3),
        "scene_size": (24, 18) if q else (64, 48),
        "scene_views": args.scene_views or (12 if q else 30),
        "orbit_views": 9 if q else 30,
        "sparse": [int(v) for v in _floats(args.sparse or ("5" if q else "5,10,20"), "--sparse")],
        "factors": _floats(args.factors or ("0,1,2" if q else "0,1,1.25,1.5,2,3,4,6,8"),
                           "--factors"),
        # Small models: the suite trains 2 students and a teacher per case and seed on a CPU;
        # what it compares is methods of equal size under the same budget, not peak quality.
        "teacher": ({"depth": 2, "width": 32, "n_coarse": 16, "n_fine": 16} if q else
                    {"depth": 4, "width": 64, "n_coarse": 32, "n_fine": 32}),
        "teacher_steps": args.teacher_steps or (30 if q else 400),
        "teacher_batch": 256 if q else 512,
        "student": (2, 32, 4) if q else (4, 128, 8),
        "student_samples": 16 if q else 64,
        "steps": args.steps or (20 if q else 300),
        "batch": args.batch or (256 if q else 512),
        "real": [str(p) for p in ([args.data] if args.data else []) + list(args.real or [])],
        "factor": args.factor or 8,
        "directions": 4,
    }
    _check_settings(s, args)
    return StabilitySettings(**s)


def _check_settings(s: dict[str, Any], args) -> None:
    """StabilityError naming the option for budgets that cannot run."""
    if s["seeds"] < 1:
        raise StabilityError(f"--seeds must be >= 1, got {s['seeds']}")
    if any(n < 2 for n in s["sparse"]):
        raise StabilityError(f"--sparse: view counts must be >= 2, got {args.sparse!r}")
    for key in ("teacher_steps", "steps", "batch"):
        if s[key] < 1:
            raise StabilityError(f"--{key.replace('_', '-')} must be >= 1, got {s[key]}")
    for path in s["real"]:
        if not Path(path).is_dir():
            raise StabilityError(f"--real {path}: dataset folder not found")
    if args.scene:
        raise StabilityError("--suite stability builds its own built-in cases; drop --scene "
                             "(real captures go in --real)")


def suite_cases(settings: StabilitySettings) -> list[Case]:
    """forward (with extrapolation), one sparse-N per --sparse count, orbit, then the real
    captures."""
    cases = [Case("forward", "builtin:forward", extrapolate=True)]
    cases += [Case(f"sparse-{n}", "builtin:forward", n_train=n) for n in settings.sparse]
    cases.append(Case("orbit", "builtin:orbit"))
    cases += [Case(f"real:{Path(p).name}", p) for p in settings.real]
    return cases
