"""Writing files atomically: every output of every command goes through here, so a crash, a kill
or a full disk leaves the previous file (or none), never a torn one, and no temp file behind.

The new content is written to a hidden temp file beside the target (same folder, so the rename
cannot cross file systems), flushed to disk, then renamed over the target.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable


class FolderNotWritable(OSError):
    """The folder of a file to write cannot be created or written; names the file and folder."""


def temp_beside(path: Path, suffix: str = ".tmp", prefix: str | None = None) -> str:
    """A new, empty, world-readable temp file in ``path``'s folder (created if missing).

    Raises FolderNotWritable (an OSError) naming ``path`` and the folder.
    """
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise FolderNotWritable(f"{path}: cannot write to the folder {path.parent} (cannot "
                                f"create folder: {err.strerror or err})") from None
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix or f".{path.name}.", suffix=suffix,
                                   dir=path.parent)
    except OSError as err:
        raise FolderNotWritable(f"{path}: cannot write to the folder {path.parent} "
                                f"({err.strerror or err})") from None
    os.fchmod(fd, 0o644)  # what a plain write gives (mkstemp's 0600 would hide it from others)
    os.close(fd)
    return tmp


def atomic_write(path: str | os.PathLike, write: Callable[[str], None], *,
                 suffix: str = ".tmp", prefix: str | None = None) -> Path:
    """Run ``write(temp path)``, fsync the temp file and rename it over ``path``.

    ``suffix``: the temp file's extension (writers that pick the format by extension, such as
    OpenImageIO, need the target's). Whatever ``write`` raises propagates after the temp file is
    removed; the target is untouched.
    """
    path = Path(path)
    tmp = temp_beside(path, suffix, prefix)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write a UTF-8 text file atomically. A full disk or an unwritable folder raises OSError
    naming ``path``; the previous file, if any, is unchanged."""

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)

    try:
        atomic_write(path, write)
    except FolderNotWritable:
        raise
    except OSError as err:
        raise OSError(f"{path}: cannot write ({err.strerror or err}); the previous file, if "
                      f"any, is unchanged") from None


def build_folder(final: str | os.PathLike, build: Callable[[Path], Any]) -> Any:
    """All-or-nothing folder: ``build(tmp)`` fills a temporary folder beside ``final``, which
    then replaces ``final`` (an earlier folder there is removed); on any failure (a full disk,
    an interrupt) the temporary folder is removed and ``final`` is left as it was. Returns what
    ``build`` returns."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
    try:
        result = build(tmp)
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return result
