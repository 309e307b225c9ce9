"""Every nerdf command: --version, and help text on every flag (issue 13, item 6)."""

from __future__ import annotations

import argparse

import pytest

from nerdf.runtime import cli_render, serve

pytest.importorskip("torch")

from nerdf.app import main_job as pipeline  # noqa: E402
from nerdf.bench import cli as bench_cli  # noqa: E402
from nerdf.bench import edge as edge_bench
from nerdf.export import cli as export_cli  # noqa: E402
from nerdf.train import cli_data, cli_train  # noqa: E402

PARSERS = {
    "nerdf-data": cli_data.build_parser, "nerdf-train": cli_train.build_parser,
    "nerdf-export": export_cli.build_parser, "nerdf-render": cli_render.build_parser,
    "nerdf-serve": serve.build_parser, "nerdf-pipeline": pipeline.build_parser,
    "nerdf-bench": bench_cli.build_parser, "nerdf-edge-bench": edge_bench.build_parser,
}
FULLY_DOCUMENTED = tuple(PARSERS)


def _parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


@pytest.mark.parametrize("name", list(PARSERS))
def test_every_command_has_version(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        PARSERS[name]().parse_args(["--version"])
    assert exit_info.value.code == 0 and "model format" in capsys.readouterr().out


@pytest.mark.parametrize("name", FULLY_DOCUMENTED)
def test_every_flag_has_help(name):
    missing = []
    for parser in _parsers(PARSERS[name]()):
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._VersionAction,
                                   argparse._SubParsersAction)):
                continue
            if action.help is None:
                missing.append(f"{parser.prog} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing
