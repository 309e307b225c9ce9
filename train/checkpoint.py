"""Checkpoints that describe themselves: plain-typed config and scene, weights, metrics.

Layout of the saved dict (everything is a plain type or a tensor, so torch.load(weights_only=True)
reads it and no pickled class is ever executed):

    {"nerdf_checkpoint": FORMAT_VERSION,
     "kind": "student" | "teacher",
     "model": {...config as plain dict..., "type": "student" | "grid" | "nerf"},
     "scene": SceneInfo.to_dict(),
     "state_dict": {...},            # model weights
     "optimizer": {...} | None,      # for --resume
     "step": int, "metrics": {...}, "train": {...run options...}, "rng": {...} | None}
"""

from __future__ import annotations

import glob
import json
import os
from pathlib import Path
from typing import Any, Callable

import torch

from nerdf.runtime.files import FolderNotWritable, atomic_write, temp_beside

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt, of another version or of the wrong kind."""


class CheckpointWriteError(OSError):
    """A checkpoint (or its metrics file) cannot be written: unwritable folder, full disk, file
    size limit. The message names the target; the previous file, if any, is left as it was."""


def _temp_prefix(path: Path) -> str:
    return f".{path.name}."


def _remove_stale_temps(path: Path) -> None:
    """Delete temp files of earlier saves of ``path`` that a SIGKILL cut short.

    One process writes a given checkpoint (rank 0 under DDP), so once its own save has been
    renamed into place every other ``.NAME.*.tmp`` beside it is debris of a killed run.
    """
    pattern = f"{glob.escape(_temp_prefix(path))}{'?' * 8}.tmp"  # mkstemp's 8 random characters
    for stale in path.parent.glob(pattern):
        stale.unlink(missing_ok=True)


def _write_error(path: Path, err: BaseException, written: int | None = None) -> CheckpointWriteError:
    if isinstance(err, OSError):
        reason = err.strerror or str(err)
    else:  # torch's zip writer reports a failed write as RuntimeError, without errno
        reason = "the write failed" + (f" after {written} bytes" if written is not None else "") + \
                 ": disk full or a file size limit?"
    return CheckpointWriteError(f"{path}: cannot write ({reason}); the previous file, if any, is "
                                f"unchanged")


def _atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    """``write(file object)`` through runtime.files.atomic_write (temp file beside ``path``,
    fsync, rename): a crash at any moment leaves the previous file or the new one, never a torn
    file; a failed write removes its temp file and raises CheckpointWriteError."""

    written: list[int] = []  # bytes on disk when a write failed (torch does not say)

    def to_file(tmp: str) -> None:
        try:
            with open(tmp, "wb") as fh:
                write(fh)
        except BaseException:
            written.append(os.path.getsize(tmp))
            raise

    try:
        atomic_write(path, to_file, prefix=_temp_prefix(path))
    except FolderNotWritable as err:
        raise CheckpointWriteError(str(err)) from None
    except (OSError, RuntimeError) as err:
        raise _write_error(path, err, written[0] if written else None) from None
    _remove_stale_temps(path)


def check_writable(path: str | Path) -> None:
    """Fail at once, not after hours of training, when ``path`` could not be saved to.

    Creates the folder if needed and a probe temp file there (removed again).
    Raises CheckpointWriteError naming the path.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointWriteError(f"{path}: is a folder, not a file name")
    try:
        os.unlink(temp_beside(path, prefix=_temp_prefix(path)))
    except FolderNotWritable as err:
        raise CheckpointWriteError(str(err)) from None


def build_checkpoint(kind: str, model: dict[str, Any], scene: dict[str, Any],
                     state_dict: dict[str, Any], *, optimizer: dict | None = None,
                     step: int = 0, metrics: dict | None = None, train: dict | None = None,
                     rng: dict | None = None) -> dict[str, Any]:
    """The one layout of a checkpoint (see the module docstring); save_checkpoint writes it.

    Args:
        kind: "student" | "teacher".
        model: the model's config as a plain dict with its "type".
        scene: SceneInfo.to_dict().
        state_dict: the weights.
        optimizer, step, metrics: for --resume and the record.
        train: the run's own state and options (elapsed time, config) for --resume.
        rng: random generator states for an exact resume.
    """
    if kind not in ("student", "teacher"):
        raise ValueError(f"checkpoint kind must be 'student' or 'teacher', got {kind!r}")
    if "type" not in model:
        raise ValueError("checkpoint model config needs its 'type'")
    return {"kind": kind, "model": model, "scene": scene, "state_dict": state_dict,
            "optimizer": optimizer, "step": int(step), "metrics": metrics or {},
            "train": train or {}, "rng": rng}


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write atomically (temp file in the same folder, fsync, rename over the target)."""
    payload = {"nerdf_checkpoint": FORMAT_VERSION, **payload}
    _atomic_write(Path(path), lambda fh: torch.save(payload, fh))


def write_json(path: str | Path, obj: Any, indent: int = 2) -> None:
    """Write a JSON file (a checkpoint's metrics) atomically, like save_checkpoint."""
    data = (json.dumps(obj, indent=indent) + "\n").encode("utf-8")
    _atomic_write(Path(path), lambda fh: fh.write(data))


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Load and validate a checkpoint (weights_only: no code from the file can run).

    Raises:
        CheckpointError naming the file and what is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, foreign pickle, refused global, ...
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: not a readable nerdf checkpoint ({first[:200]})") from None
    if not isinstance(data, dict) or "nerdf_checkpoint" not in data:
        raise CheckpointError(f"{path}: not a nerdf checkpoint (no 'nerdf_checkpoint' field)")
    version = data["nerdf_checkpoint"]
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r} is not supported "
                              f"(this nerdf reads version {FORMAT_VERSION})")
    for key in ("kind", "model", "scene", "state_dict"):
        if key not in data:
            raise CheckpointError(f"{path}: checkpoint lacks the field {key!r}")
    if kind is not None and data["kind"] != kind:
        raise CheckpointError(f"{path}: expected a {kind} checkpoint, found a {data['kind']!r} one")
    return data
