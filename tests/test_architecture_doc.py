"""docs/architecture.md matches the tree: every module of every wing is listed under its wing,
every console script's entry point is named in the command table, and the import contract names
the same wings in the same order as the doc draws them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+ (pyproject is read as TOML)

REPO = Path(__file__).resolve().parents[1]
DOC = (REPO / "docs" / "architecture.md").read_text()
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
WINGS = ["app", "bench", "export", "train", "runtime"]


def _section(wing: str) -> str:
    """The doc's module table of one wing: from its '### wing/' heading to the next heading."""
    match = re.search(rf"^### {wing}/\n(.*?)(?=^#)", DOC, flags=re.M | re.S)
    assert match, f"docs/architecture.md has no '### {wing}/' module table"
    return match.group(1)


@pytest.mark.parametrize("wing", WINGS)
def test_every_module_is_listed_under_its_wing(wing):
    listed = set(re.findall(r"^\| `([a-z_0-9]+\.py)` \|", _section(wing), flags=re.M))
    on_disk = {p.name for p in (REPO / wing).glob("*.py") if p.name != "__init__.py"}
    assert on_disk - listed == set(), f"{wing}/ modules missing from docs/architecture.md"
    assert listed - on_disk == set(), f"docs/architecture.md lists {wing}/ modules that are gone"


def test_every_command_names_its_home():
    table = DOC[DOC.index("## Which wing owns each command"):DOC.index("## Where each concept")]
    for command, target in PYPROJECT["project"]["scripts"].items():
        module = target.split(":")[0]              # nerdf.app.main_job
        wing, name = module.split(".")[1:3]
        row = next((line for line in table.splitlines() if line.startswith(f"| `{command}`")),
                   None)
        assert row is not None, f"{command} has no row in the command table"
        assert f"`{wing}/{name}.py`" in row, (command, row)


def test_the_contract_draws_the_same_layers_as_the_doc():
    layers = next(c for c in PYPROJECT["tool"]["importlinter"]["contracts"]
                  if c["type"] == "layers")["layers"]
    assert layers == [f"nerdf.{w}" for w in WINGS]
    assert " > ".join(WINGS) in DOC
    packages = PYPROJECT["tool"]["setuptools"]["packages"]
    assert sorted(packages) == sorted(f"nerdf.{w}" for w in WINGS)
