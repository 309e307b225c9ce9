"""nerdf-bench --suite training (bench/training_chart.py): the training-speed chart runs end to end
on a tiny built-in scene and its figures hold together."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nerdf.bench.cli import main as bench_main
from nerdf.runtime.images import read_image

# Slow lane: two end-to-end training runs, 20-26 s each.
pytestmark = pytest.mark.slow


class TestTrainingChart:
    """One command: teacher, NeRDF, NeLF, a chart and its table."""

    def test_quick_run_writes_chart_and_figures(self, tmp_path, scene_cache, capsys):
        out = tmp_path / "chart"
        code = bench_main(["--scene", "builtin:forward", "--suite", "training", "--quick",
                           "--cache", str(scene_cache), "-o", str(out), "--threads", "1"])
        assert code == 0, capsys.readouterr().err
        result = json.loads((out / "training.json").read_text())
        series = result["series"]
        assert set(series) == {"teacher", "NeRDF", "NeLF"}
        teacher_end = series["teacher"]["cpu_minutes"]
        assert teacher_end > 0 and series["teacher"]["curve"]
        for name in ("NeRDF", "NeLF"):
            curve = series[name]["curve"]
            assert len(curve) >= 3
            xs = [p["cpu_minutes"] for p in curve]
            assert xs == sorted(xs) and xs[0] >= teacher_end   # students start after the teacher
            assert all(np.isfinite(p["psnr"]) for p in curve)
            assert series[name]["steps"] == 30
        assert series["NeRDF"]["disparity_error_vs_teacher"] is not None
        assert series["NeLF"]["disparity_error_vs_teacher"] is None   # NeLF renders no depth
        assert result["student"]["grid"] == "vm"   # a grid teacher: its tables are copied
        assert "cpu_flags" in result["machine"]
        image = read_image(out / "training.png")
        assert image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0
        table = (out / "training.md").read_text()
        assert "| NeRDF |" in table and "| NeLF |" in table

    def test_resume_keeps_finished_students(self, tmp_path, scene_cache, capsys):
        out = tmp_path / "chart"
        args = ["--scene", "builtin:forward", "--suite", "training", "--quick", "--cache",
                str(scene_cache), "-o", str(out), "--threads", "1"]
        assert bench_main(args) == 0, capsys.readouterr().err
        before = json.loads((out / "training.json").read_text())["series"]
        stamp = (out / "nerdf.pt").stat().st_mtime_ns
        assert bench_main(args + ["--resume", "--teacher", str(out / "teacher.pt")]) == 0
        after = json.loads((out / "training.json").read_text())["series"]
        assert (out / "nerdf.pt").stat().st_mtime_ns == stamp   # not trained again
        assert after["NeRDF"] == before["NeRDF"] and after["NeLF"] == before["NeLF"]
        assert after["teacher"]["curve"] == before["teacher"]["curve"]   # its recorded curve

    def test_needs_exactly_one_source(self, tmp_path, capsys):
        code = bench_main(["--suite", "training", "-o", str(tmp_path / "x")])
        assert code == 2
        assert "exactly one" in capsys.readouterr().err
