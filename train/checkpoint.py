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

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt, of another version or of the wrong kind."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write atomically: a temp file in the same folder, fsync, then rename over the target.

    A crash at any moment leaves either the previous checkpoint or the new one, never a torn file.
    """
    path = Path(path)
    payload = {"nerdf_checkpoint": FORMAT_VERSION, **payload}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
