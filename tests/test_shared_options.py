"""One definition of each shared command-line option: ``--threads``, ``-o/--output``, ``--quiet``
and ``--debug`` are added only through runtime/cli_common.py, so they have one spelling, one type
and one default in every command; and the shared ``--threads`` behaves the same everywhere."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

from nerdf.runtime.cli_common import add_output, add_threads, positive_int, thread_counts

REPO = Path(__file__).resolve().parents[1]
SHARED = {"--threads", "-o", "--output", "--quiet", "--debug"}
HOME = REPO / "runtime" / "cli_common.py"


def _private_definitions() -> list[str]:
    found = []
    for folder in ("app", "bench", "export", "train", "runtime", "scripts"):
        for path in sorted((REPO / folder).glob("*.py")):
            if path == HOME:
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                        and node.func.attr == "add_argument"):
                    names = {a.value for a in node.args if isinstance(a, ast.Constant)}
                    if names & SHARED:
                        found.append(f"{path.relative_to(REPO)}:{node.lineno} {sorted(names)}")
    return found


def test_shared_options_are_defined_only_in_cli_common():
    assert _private_definitions() == []


class TestThreads:
    def _parse(self, argv, **kwargs):
        p = argparse.ArgumentParser()
        add_threads(p, **kwargs)
        return p.parse_args(argv).threads

    def test_default_is_none_meaning_all_physical_cores(self):
        assert self._parse([]) is None and self._parse([], many=True) is None

    def test_a_fixed_default_is_parsed_and_named_in_the_help(self):
        p = argparse.ArgumentParser()
        add_threads(p, "profiled threads", default=1)
        assert p.parse_args([]).threads == 1 and p.parse_args(["--threads", "2"]).threads == 2
        assert "(default: 1)" in p.format_help() and "physical cores" not in p.format_help()

    def test_one_count_and_a_list(self):
        assert self._parse(["--threads", "3"]) == 3
        assert self._parse(["--threads", "1,2"], many=True) == [1, 2]

    @pytest.mark.parametrize("bad", ["0", "-1", "two", "1.5"])
    def test_bad_counts_are_usage_errors(self, bad, capsys):
        with pytest.raises(SystemExit) as stop:
            self._parse(["--threads", bad])
        assert stop.value.code == 2 and "--threads" in capsys.readouterr().err
        with pytest.raises(argparse.ArgumentTypeError):
            thread_counts(f"1,{bad}")

    def test_positive_int_names_the_value(self):
        with pytest.raises(argparse.ArgumentTypeError, match="got 0"):
            positive_int("0")


def test_output_is_a_path_with_aliases():
    p = argparse.ArgumentParser()
    add_output(p, "where", dest="out", aliases=("--out",), default=Path("runs/demo"))
    assert p.parse_args([]).out == Path("runs/demo")
    assert p.parse_args(["--out", "x"]).out == Path("x") == p.parse_args(["-o", "x"]).out
