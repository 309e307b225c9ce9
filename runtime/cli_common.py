"""What every nerdf command does with errors: one line naming the file and field, exit 2 for bad
input (any ValueError, OSError about a user path), 1 for internal errors; a traceback only with
--debug."""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path
from typing import Callable

from nerdf.runtime.contract import FORMAT_VERSION

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 1


class CommandFailure(RuntimeError):
    """A failure that is neither bad input nor a bug (a model that renders NaN): exit 1 with
    its one-line message."""


def run_command(name: str, body: Callable[[], int | None], debug: bool = False) -> int:
    """Run a command body, turning exceptions into one-line messages and exit codes."""
    try:
        return int(body() or 0)
    except CommandFailure as err:
        if debug:
            traceback.print_exc()
        print(f"{name}: error: {err}", file=sys.stderr)
        return EXIT_INTERNAL
    except KeyboardInterrupt as err:  # Ctrl-C, or a trainer stopped by SIGTERM (which says so)
        print(f"{name}: interrupted" + (f": {err}" if str(err) else ""), file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
            PermissionError) as err:
        if debug:
            traceback.print_exc()
        print(f"{name}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as err:  # disk full, I/O errors: the environment, reported plainly
        if debug:
            traceback.print_exc()
        print(f"{name}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as err:  # a bug: say so, keep it to one line unless asked
        if debug:
            traceback.print_exc()
        print(f"{name}: internal error: {type(err).__name__}: {err} (rerun with --debug)",
              file=sys.stderr)
        return EXIT_INTERNAL


def package_version() -> str:
    """The installed nerdf distribution's version ("unknown" when run from an uninstalled tree)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("nerdf")
    except PackageNotFoundError:
        return "unknown"


def add_version(parser) -> None:
    """``--version`` on a command: the package version and the ONNX model format it reads."""
    parser.add_argument("--version", action="version",
                        version=f"%(prog)s {package_version()} (model format {FORMAT_VERSION})")


def add_renamed(parser, old: str, new: str) -> None:
    """An option that was renamed: giving ``old`` fails (exit 2) with one line naming ``new``.

    ``--size`` means the student's network size (nerdf-train --size fixed|auto) and nothing else;
    image sizes are ``--scene-size`` (a built-in scene's views) and ``--frame-size`` (a benchmark
    frame)."""
    class _Renamed(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            parser.error(f"{old} is now {new} (--size is only the student's size, in nerdf-train)")

    parser.add_argument(old, action=_Renamed, nargs="?", help=argparse.SUPPRESS)


# The options every nerdf command shares, defined once so that each has one spelling, one type
# and one default everywhere. Each command still says, in ``what``, what the option means to it.

def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def thread_counts(text: str) -> list[int]:
    """argparse type: ``1,2`` -> [1, 2], each a whole number >= 1."""
    return [positive_int(part) for part in str(text).split(",")]


def add_threads(parser, what: str = "CPU threads", *, many: bool = False,
                default: int | None = None) -> None:
    """``--threads N``: default None, meaning all physical cores (runtime/cpu.py); whole >= 1.
    ``many``: a benchmark that times several counts side by side takes a comma list (``1,2``).
    ``default``: a fixed count instead (a profiler that times one thread unless told)."""
    where = "all physical cores" if default is None else str(default)
    parser.add_argument("--threads", type=thread_counts if many else positive_int,
                        default=default,
                        help=f"{what} (default: {where}"
                             f"{'; a comma list times each, interleaved' if many else ''})")


def add_output(parser, what: str, *, required: bool = False, default=None, dest: str | None = None,
               aliases: tuple[str, ...] = ()) -> None:
    """``-o`` / ``--output`` (plus any old ``aliases``): a path, as a ``pathlib.Path``."""
    kwargs = {"dest": dest} if dest else {}
    parser.add_argument("-o", "--output", *aliases, type=Path, required=required, default=default,
                        help=what, **kwargs)


def add_quiet(parser, what: str = "no progress output") -> None:
    """``--quiet``: the command prints no progress (results and errors still appear)."""
    parser.add_argument("--quiet", action="store_true", help=what)


def add_debug(parser) -> None:
    """``--debug``: full tracebacks instead of one-line errors (run_command)."""
    parser.add_argument("--debug", action="store_true", help="show tracebacks")


def parse_wxh(text: str, option: str) -> tuple[int, int]:
    """``WxH`` (e.g. ``128x96``) -> (width, height); ValueError naming ``option`` otherwise.
    Range checks belong to whoever uses the size (a camera, a scene)."""
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"{option} must look like 128x96, got {text!r}") from None
    return w, h


def emit(text: str) -> None:
    """Print to stdout; a reader that went away (``| head``) is not an error."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        # Point stdout at /dev/null so the interpreter's final flush does not fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
