"""Model no more than a scene needs: pick the student size by short runs from small to large.

    nerdf-train student ... --size auto [--max-loss 0.5 | --target-psnr DB | --target-fps F]

Candidates (depth D, width W, Fourier K, samples S) are tried cheapest first (FLOPs per ray).
Each is distilled for a short run (``search_steps``) and scored on the held-out views; FPS comes
from a caller-supplied timer (the CLI times the exported graph in onnxruntime on one frame), so
the rules below can use it:

- ``max_loss`` (the default rule, 0.5 dB): keep growing while a size gains at least
  ``max_loss`` over the best PSNR so far; stop after ``patience`` sizes in a row gain less, and
  choose the cheapest size tried within ``max_loss`` of the best. One stall is not enough to stop
  by default (patience 2): short runs under-rate the larger sizes (on the built-in forward scene
  D=4 W=128 gained only 0.06 dB over D=2 W=64 after 200 steps, yet 2 dB after 1000).
- ``target_psnr``: the first (cheapest) size whose short-run PSNR reaches the target; the
  largest tried when none does.
- ``target_fps``: sizes slower than the target are not trained at all; among the rest the
  ``max_loss`` rule applies.

The chosen size is then trained fully by the caller; ``SizeSearch.record()`` is the dictionary
stored in the run's metrics (every candidate, its FLOPs, FPS, PSNR, steps and seconds).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

# The paper's default NeRDF (D=8, W=384, K=12, S=64) closes the ladder.
DEFAULT_LADDER: tuple[tuple[int, int, int, int], ...] = (
    (2, 64, 4, 32),
    (4, 128, 8, 48),
    (4, 192, 8, 64),
    (6, 256, 12, 64),
    (8, 384, 12, 64),
)
PAPER_DEFAULT = (8, 384, 12, 64)


class SizeSearchError(ValueError):
    """Bad search options (message names the option)."""


@dataclass(frozen=True)
class Candidate:
    depth: int
    width: int
    n_fourier: int
    n_samples: int

    @property
    def label(self) -> str:
        return f"D{self.depth}W{self.width}K{self.n_fourier}S{self.n_samples}"


def parse_ladder(text: str) -> list[Candidate]:
    """'2x64x4x32,4x128x8x48' -> candidates (D x W x K x S each)."""
    out = []
    for item in text.split(","):
        try:
            d, w, k, s = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise SizeSearchError(f"--size-ladder: {item!r} is not DxWxKxS (e.g. 4x128x8x48)") from None
        if min(d, w, k, s) < 1:
            raise SizeSearchError(f"--size-ladder: {item!r} has a value below 1")
        out.append(Candidate(d, w, k, s))
    if not out:
        raise SizeSearchError("--size-ladder is empty")
    return out


@dataclass
class Trial:
    candidate: Candidate
    flops_per_ray: int
    fps: float | None = None
    model_bytes: int | None = None      # weights and feature tables (float32), what ships
    psnr: float | None = None
    steps: int = 0
    seconds: float = 0.0
    skipped: str | None = None          # why it was not trained (e.g. slower than --target-fps)

    def to_dict(self) -> dict[str, Any]:
        out = {"size": self.candidate.label, **asdict(self.candidate)}
        out.update({k: v for k, v in asdict(self).items() if k != "candidate"})
        return out


@dataclass
class SizeSearch:
    """The search state; ``run`` fills ``trials`` and ``chosen``."""

    ladder: list[Candidate]
    max_loss: float = 0.5
    target_psnr: float | None = None
    target_fps: float | None = None
    patience: int = 2
    trials: list[Trial] = field(default_factory=list)
    chosen: Candidate | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        if not self.ladder:
            raise SizeSearchError("size search: the ladder is empty")
        if not (self.max_loss > 0 and math.isfinite(self.max_loss)):
            raise SizeSearchError(f"--max-loss must be a positive number of dB, got {self.max_loss}")
        if self.target_psnr is not None and self.target_fps is not None:
            raise SizeSearchError("--target-psnr and --target-fps are alternatives; give one")
        if int(self.patience) < 1:
            raise SizeSearchError(f"--patience must be >= 1, got {self.patience}")
        if self.target_fps is not None and not self.target_fps > 0:
            raise SizeSearchError(f"--target-fps must be > 0, got {self.target_fps}")

    def run(self, flops: Callable[[Candidate], int], time_fps: Callable[[Candidate], float] | None,
            short_run: Callable[[Candidate], tuple[float, int, float]],
            log: Callable[[str], None] = lambda m: None,
            model_bytes: Callable[[Candidate], int] | None = None) -> Candidate:
        """Try the ladder cheapest first.

        Args:
            flops: FLOPs per ray of a candidate.
            time_fps: frames per second of a candidate (untrained weights suffice), or None.
            short_run: distil a candidate briefly -> (held-out PSNR, steps, seconds).
            model_bytes: bytes of a candidate's weights with its feature grid (recorded, so
                that a grid's size is counted beside the MLP's FLOPs), or None.
        Returns:
            the chosen candidate (also in ``self.chosen``).
        """
        ladder = sorted(self.ladder, key=flops)
        best: Trial | None = None
        stalls = 0
        for cand in ladder:
            trial = Trial(cand, int(flops(cand)))
            if model_bytes is not None:
                trial.model_bytes = int(model_bytes(cand))
            self.trials.append(trial)
            if time_fps is not None:
                trial.fps = float(time_fps(cand))
            if self.target_fps is not None and trial.fps is not None and trial.fps < self.target_fps:
                trial.skipped = f"{trial.fps:.3g} FPS < --target-fps {self.target_fps:g}"
                log(f"size search: {cand.label} skipped ({trial.skipped})")
                continue
            trial.psnr, trial.steps, trial.seconds = short_run(cand)
            log(f"size search: {cand.label} {trial.flops_per_ray / 1e6:.2f} MFLOP/ray, "
                f"{trial.psnr:.2f} dB after {trial.steps} steps"
                + (f", {trial.fps:.3g} FPS" if trial.fps is not None else ""))
            if self.target_psnr is not None:
                if trial.psnr >= self.target_psnr:
                    return self._choose(cand, f"cheapest size reaching --target-psnr "
                                              f"{self.target_psnr:g} dB")
            elif best is not None and trial.psnr - best.psnr < self.max_loss:
                stalls += 1
                if stalls >= self.patience:
                    if trial.psnr > best.psnr:
                        best = trial
                    return self._choose_within(best, f"{stalls} size(s) in a row gained less "
                                                     f"than --max-loss {self.max_loss:g} dB")
            else:
                stalls = 0
            if best is None or trial.psnr > best.psnr:
                best = trial
        if best is None:
            raise SizeSearchError(f"size search: no size reaches --target-fps {self.target_fps:g} "
                                  f"(fastest: {max(t.fps or 0 for t in self.trials):.3g} FPS)")
        if self.target_psnr is not None:
            return self._choose(best.candidate, f"no size reached --target-psnr "
                                                f"{self.target_psnr:g} dB; the best one")
        limit = (f"within --target-fps {self.target_fps:g}; "
                 if any(t.skipped for t in self.trials) else "")
        return self._choose_within(best, f"{limit}the ladder ended")

    def _choose_within(self, best: Trial, why: str) -> Candidate:
        """The cheapest trained size within max_loss of the best PSNR."""
        ok = [t for t in self.trials if t.psnr is not None and t.psnr >= best.psnr - self.max_loss]
        pick = min(ok, key=lambda t: t.flops_per_ray)
        return self._choose(pick.candidate, f"{why}; cheapest within {self.max_loss:g} dB of "
                                            f"{best.candidate.label} ({best.psnr:.2f} dB)")

    def _choose(self, cand: Candidate, reason: str) -> Candidate:
        self.chosen, self.reason = cand, reason
        return cand

    def record(self) -> dict[str, Any]:
        return {"rule": ("target_psnr" if self.target_psnr is not None else
                         "target_fps+max_loss" if self.target_fps is not None else "max_loss"),
                "max_loss_db": self.max_loss, "target_psnr": self.target_psnr,
                "target_fps": self.target_fps, "patience": self.patience,
                "chosen": self.chosen.label if self.chosen else None, "reason": self.reason,
                "trials": [t.to_dict() for t in self.trials]}


# --------------------------------------------------------------------------- the encoding


@dataclass(frozen=True)
class Encoding:
    """The cheap end of the first layer: N path points and L positional-encoding octaves."""

    n_points: int
    pe_freqs: int

    @property
    def label(self) -> str:
        return f"N{self.n_points}L{self.pe_freqs}"


def encoding_ladder(n_points: int, pe_freqs: int) -> list[Encoding]:
    """The given encoding first, then cheaper ones: half and a quarter of the path points (at
    least 2) crossed with 2 and 4 fewer octaves (at least 2)."""
    points = sorted({n for n in (n_points, n_points // 2, n_points // 4) if n >= 2} | {n_points},
                    reverse=True)
    octaves = sorted({f for f in (pe_freqs, pe_freqs - 2, pe_freqs - 4) if f >= 2} | {pe_freqs},
                     reverse=True)
    base = Encoding(n_points, pe_freqs)
    return [base] + [Encoding(n, f) for n in points for f in octaves if Encoding(n, f) != base]


def choose_encoding(trials: list[dict], max_loss: float) -> dict:
    """The cheapest (FLOPs per ray) trial within ``max_loss`` dB of the first (the size's own
    encoding). Each trial: {"encoding": Encoding, "flops_per_ray", "psnr", ...}."""
    if not trials:
        raise SizeSearchError("encoding search: no trial")
    base = trials[0]
    ok = [t for t in trials if t["psnr"] is not None and t["psnr"] >= base["psnr"] - max_loss]
    return min(ok, key=lambda t: (t["flops_per_ray"], -t["psnr"]))
