"""Feature tables stored compactly in the graph (export/tables.py, ``nerdf-export --tables``):
the rewrite keeps the graph's answers, shrinks the bytes, is chosen by measurement, and leaves
students without tables alone."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from helpers.scene_infos import ndc_scene
from helpers.students import make_student, vm_student
from helpers.teachers import textured_teacher
from nerdf.export import onnx_export as ox
from nerdf.export.errors import ExportError
from nerdf.export.parity import cpu_session, run_session
from nerdf.export.rays import parity_rays
from nerdf.export.tables import compress_tables, quantize_columns, table_bytes, table_initializers
from nerdf.runtime.model import NerdfModel


@pytest.fixture(scope="module")
def vm_graph(tmp_path_factory):
    """(student, fp32 model path) of a tiny vm student, its density kept as VM tables."""
    folder = tmp_path_factory.mktemp("tables")
    scene = ndc_scene()
    student = vm_student(scene, textured_teacher(scene))
    ox.export_student(student, folder / "fp32.onnx", bench=False, density_lattice="off")
    return student, folder / "fp32.onnx"


def _render(path, o, d):
    sess = cpu_session(path)
    return run_session(sess, o, d)


class TestRewrite:
    """fp16 and int8 tables answer like fp32, in fewer bytes."""

    def test_tables_found(self, vm_graph):
        _, path = vm_graph
        tables = table_initializers(onnx.load(str(path)))
        assert len(tables) >= 2   # the density and appearance xy planes at least
        assert all(len(t.dims) == 2 for t in tables.values())   # no lattice in this one

    @pytest.mark.parametrize("fmt, ratio, tol", [("fp16", 2.0, 2e-3), ("int8", 4.0, 3e-2)])
    def test_outputs_close_and_bytes_shrink(self, vm_graph, tmp_path, fmt, ratio, tol):
        _, path = vm_graph
        model = onnx.load(str(path))
        small, report = compress_tables(model, fmt)
        assert report["bytes_before"] / report["bytes_after"] == pytest.approx(ratio, rel=0.05)
        assert table_bytes(small) == report["bytes_after"] - (
            0 if fmt == "fp16" else sum(4 * t.dims[1] for t in table_initializers(model).values()))
        onnx.save(small, str(tmp_path / "small.onnx"))
        o, d = parity_rays(ndc_scene(), 2048)
        ref, got = _render(path, o, d), _render(tmp_path / "small.onnx", o, d)
        assert np.abs(got["rgb"] - ref["rgb"]).max() < tol
        assert np.abs(got["rgb"] - ref["rgb"]).max() > 0   # the tables did change

    @pytest.mark.parametrize("fmt, tol", [("fp16", 2e-3), ("int8", 3e-2)])
    def test_a_density_lattice_is_a_one_column_table(self, tmp_path, fmt, tol):
        """--vm-density-volume's lattice travels as a 1-D Gather source; it compresses too."""
        from nerdf.train.teacher_features import vm_config_from_teacher

        scene = ndc_scene()
        teacher = textured_teacher(scene)
        vm = vm_config_from_teacher(teacher, 1.0, "points", density_volume=1.0)
        student = vm_student(scene, teacher, vm=vm)
        ox.export_student(student, tmp_path / "fp32.onnx", bench=False)
        model = onnx.load(str(tmp_path / "fp32.onnx"))
        flat = [t for t in table_initializers(model).values() if len(t.dims) == 1]
        assert len(flat) == 1 and flat[0].dims[0] == int(np.prod(vm["density_volume"]))
        small, report = compress_tables(model, fmt)
        assert report["tables"] == len(table_initializers(model))
        onnx.save(small, str(tmp_path / "small.onnx"))
        o, d = parity_rays(scene, 2048)
        ref, got = _render(tmp_path / "fp32.onnx", o, d), _render(tmp_path / "small.onnx", o, d)
        assert 0 < np.abs(got["rgb"] - ref["rgb"]).max() < tol

    def test_quantize_columns_round_trip(self):
        rng = np.random.default_rng(0)
        table = rng.normal(size=(300, 5)).astype(np.float32) * np.array([1, 10, 0.1, 0, 3],
                                                                        np.float32)
        q, scale = quantize_columns(table)
        assert q.dtype == np.int8 and scale.shape == (5,)
        assert np.abs(q * scale - table).max() <= scale.max() / 2 + 1e-6
        assert np.all(q[:, 3] == 0) and scale[3] == 1.0

    def test_bad_format_refused(self, vm_graph):
        with pytest.raises(ValueError, match="fp16 or int8"):
            compress_tables(onnx.load(str(vm_graph[1])), "int4")


class TestExport:
    """nerdf-export --tables: measured, recorded, served."""

    def test_auto_records_the_choice_and_serves(self, vm_graph, tmp_path):
        student, _ = vm_graph
        report = ox.export_student(student, tmp_path / "auto.onnx", bench=False, tables="auto")
        choice = report["tables"]
        assert choice["format"] in ("int8", "fp16", "fp32")
        first = next(iter(choice["tried"]))
        assert first == "int8"   # the most compact is tried first
        if choice["format"] != "fp32":
            assert choice["tried"][choice["format"]]["within"]
        model = NerdfModel.open(tmp_path / "auto.onnx")
        assert model.metadata["tables"]["format"] == choice["format"]
        o, d = parity_rays(student.scene, 256)
        out = model.render_rays(o, d)
        assert np.isfinite(out["rgb"]).all()

    def test_students_without_tables_unchanged(self, tmp_path):
        report = ox.export_student(make_student(ndc_scene()), tmp_path / "plain.onnx", bench=False,
                                   tables="int8")
        assert "tables" not in report

    def test_fp16_graph_with_tables_refused(self, vm_graph, tmp_path):
        with pytest.raises(ExportError, match="--tables"):
            ox.export_student(vm_graph[0], tmp_path / "x.onnx", bench=False, tables="int8",
                              precision="fp16")
        assert not (tmp_path / "x.onnx").exists()
