"""Every console command answers --version (package and model-format versions) and exits 0;
the main job takes -o/--output like every other command."""

import pytest

from nerdf.app.cli_train import main as train_main
from nerdf.app.main_job import build_parser as pipeline_parser
from nerdf.app.main_job import main as pipeline_main
from nerdf.bench.cli import main as bench_main
from nerdf.bench.edge import main as edge_main
from nerdf.export.cli import main as export_main
from nerdf.runtime.cli_common import package_version
from nerdf.runtime.cli_render import main as render_main
from nerdf.runtime.contract import FORMAT_VERSION
from nerdf.runtime.serve import main as serve_main
from nerdf.train.cli_data import main as data_main

COMMANDS = {"nerdf-data": data_main, "nerdf-train": train_main, "nerdf-export": export_main,
            "nerdf-render": render_main, "nerdf-serve": serve_main,
            "nerdf-pipeline": pipeline_main, "nerdf-bench": bench_main,
            "nerdf-edge-bench": edge_main}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_version(name, capsys):
    try:   # some mains turn argparse's exit into their return value
        code = COMMANDS[name](["--version"])
    except SystemExit as stop:
        code = stop.code
    assert code in (0, None)
    out = capsys.readouterr().out.strip()
    assert out == f"{name} {package_version()} (model format {FORMAT_VERSION})"
    assert package_version() != "unknown"   # the suite runs against the installed package


def test_pipeline_takes_o_and_the_older_out(tmp_path):
    for flag in ("-o", "--output", "--out"):
        assert pipeline_parser().parse_args([flag, str(tmp_path)]).out == tmp_path
