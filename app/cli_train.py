"""``nerdf-train``: the command. Its options and training runs are ``train/cli_train.py``; this
entry point adds the one part that composes wings, ``student --size auto``, whose candidates are
exported and timed as deployed (``app/choose_size.py``)."""

from __future__ import annotations

from nerdf.app.choose_size import choose_size
from nerdf.runtime.cli_common import run_command
from nerdf.train.cli_train import build_parser, dispatch


def main(argv: list[str] | None = None) -> int:
    """Entry point of nerdf-train; returns the exit status."""
    args = build_parser().parse_args(argv)
    return run_command("nerdf-train", lambda: dispatch(args, choose_size), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
