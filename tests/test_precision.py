"""Precision chosen per CPU: nerdf-export --precision auto measures int8 against fp32 on the
exporting machine, records what it measured on which CPU, and the runtime warns on a CPU without
the instructions that choice assumed."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from helpers.scene_infos import ndc_scene
from nerdf.export import cli as export_cli
from nerdf.export.onnx_export import export_student
from nerdf.export.precision import choose_precision
from nerdf.runtime import cpu
from nerdf.runtime.model import NerdfModel
from nerdf.train.checkpoint import build_checkpoint, save_checkpoint
from nerdf.train.student import Student, StudentConfig

SMALL = dict(depth=2, width=64, n_fourier=4, n_points=4, n_samples=16, pe_freqs=4, sh_degrees=2)


def _student(seed: int = 0) -> Student:
    torch.manual_seed(seed)
    return Student(StudentConfig(**SMALL), ndc_scene())


def _metadata(path) -> dict:
    return {p.key: json.loads(p.value) for p in onnx.load(str(path)).metadata_props}


class TestCpuRecord:
    """What the machine record says about this CPU."""

    def test_flags_are_the_documented_booleans(self):
        flags = cpu.cpu_flags()
        assert set(flags) == set(cpu.FLAGS)
        assert all(isinstance(v, bool) for v in flags.values())
        assert cpu.physical_cores() >= 1 and cpu.cpu_model()

    def test_cpuinfo_parsing_counts_physical_cores_not_hyperthreads(self):
        block = "processor : {i}\nmodel name : Test CPU\nflags : fpu avx2 amx_tile amx_int8\n" \
                "physical id : 0\ncore id : {c}\n\n"
        text = "".join(block.format(i=i, c=i // 2) for i in range(8))
        model, flags, cores = cpu._cpuinfo_fields(text)
        assert model == "Test CPU" and len(cores) == 4
        assert cpu.flags_from_names(flags)["amx"] and not cpu.flags_from_names(flags)["avx512_vnni"]

    def test_missing_for_names_what_the_recording_cpu_had(self, monkeypatch):
        monkeypatch.setattr(cpu, "cpu_flags", lambda: {f: False for f in cpu.FLAGS})
        assert cpu.missing_for({"amx": True, "avx512_vnni": True, "avx_vnni": False}) == \
            ["amx", "avx512_vnni"]
        monkeypatch.setattr(cpu, "cpu_flags", lambda: {**{f: False for f in cpu.FLAGS},
                                                      "avx_vnni": True})
        assert cpu.missing_for({"amx": True}) == []


@pytest.mark.slow  # measures int8 against fp32 exports: 3-5 s each
class TestPrecisionChoice:
    """--precision auto and int8: what ships and what the file records."""

    def test_auto_records_the_measurement_and_ships_what_it_chose(self, tmp_path):
        report = export_student(_student(), tmp_path / "m.onnx", bench=False, precision="auto")
        choice = report["precision_choice"]
        assert choice["chosen"] in ("fp32", "int8")
        assert choice["us_per_ray"]["fp32"] > 0 and choice["us_per_ray"]["int8"] > 0
        assert choice["cpu_flags"] == cpu.cpu_flags() and choice["cpu_model"] == cpu.cpu_model()
        meta = _metadata(tmp_path / "m.onnx")
        assert meta["precision"] == choice["chosen"] == report["precision"]
        assert meta["precision_choice"]["chosen"] == choice["chosen"]
        # Only the shipped file is written (no int8 copy unless --int8).
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]
        model = NerdfModel.open(tmp_path / "m.onnx")
        out = model.render_camera(model.default_camera.resized(16, 12))
        assert np.isfinite(out["rgb"]).all()

    def test_choice_rule_refuses_int8_that_loses_too_much(self, tmp_path):
        export_student(_student(), tmp_path / "a.onnx", bench=False, int8=True)
        lossy = {"psnr_loss_db": 0.31, "psnr_vs_fp32_db": None}
        exact = {"psnr_loss_db": 0.0, "psnr_vs_fp32_db": None}
        scene = ndc_scene()
        paths = (tmp_path / "a.onnx", tmp_path / "a.int8.onnx")
        assert choose_precision(*paths, lossy, scene)["chosen"] == "fp32"
        fast = choose_precision(*paths, exact, scene)
        assert fast["chosen"] == ("int8" if fast["int8_speedup"] > 1.05 else "fp32")

    def test_int8_on_request_with_the_copy_beside(self, tmp_path):
        report = export_student(_student(), tmp_path / "m.onnx", bench=False, precision="int8",
                                int8=True)
        assert _metadata(tmp_path / "m.onnx")["precision"] == "int8"
        assert _metadata(tmp_path / "m.int8.onnx")["precision"] == "int8"
        assert report["precision_choice"]["chosen"] == "int8"

    def test_runtime_warns_on_a_cpu_without_the_recorded_instructions(self, tmp_path, monkeypatch):
        export_student(_student(), tmp_path / "m.onnx", bench=False, precision="int8")
        model = onnx.load(str(tmp_path / "m.onnx"))
        for prop in model.metadata_props:  # as if chosen on an AMX machine
            if prop.key == "precision_choice":
                prop.value = json.dumps({"chosen": "int8", "cpu_model": "Xeon AMX",
                                         "cpu_flags": {"amx": True, "avx512_vnni": True}})
        onnx.save(model, str(tmp_path / "m.onnx"))
        monkeypatch.setattr(cpu, "cpu_flags", lambda: {f: False for f in cpu.FLAGS})
        warnings = NerdfModel.open(tmp_path / "m.onnx").warnings
        assert len(warnings) == 1 and "amx" in warnings[0] and "--precision auto" in warnings[0]
        monkeypatch.setattr(cpu, "cpu_flags", lambda: {f: True for f in cpu.FLAGS})
        assert NerdfModel.open(tmp_path / "m.onnx").warnings == []

    def test_cli_precision_auto_prints_the_choice(self, tmp_path, capsys):
        student = _student()
        ckpt = tmp_path / "s.pt"
        save_checkpoint(ckpt, build_checkpoint("student", {"type": "student",
                                                           **student.config.to_dict()},
                                               student.scene.to_dict(), student.state_dict()))
        assert export_cli.main([str(ckpt), "--precision", "auto", "--no-bench"]) == 0
        out = capsys.readouterr().out
        assert "precision: " in out and cpu.cpu_model() in out
        assert (tmp_path / "s.onnx").is_file()

    def test_fp16_for_gpu_providers_meets_its_parity_bound(self, tmp_path):
        report = export_student(_student(), tmp_path / "h.onnx", bench=False, precision="fp16")
        assert report["fp16"]["parity_max_abs"] <= 1e-3 and report["precision"] == "fp16"
        model = onnx.load(str(tmp_path / "h.onnx"))
        assert any(init.data_type == onnx.TensorProto.FLOAT16 for init in model.graph.initializer)
        assert _metadata(tmp_path / "h.onnx")["precision"] == "fp16"
        m = NerdfModel.open(tmp_path / "h.onnx")          # float32 in and out, as the contract says
        out = m.render_camera(m.default_camera.resized(16, 12))
        assert out["rgb"].dtype == np.float32 and np.isfinite(out["rgb"]).all()

    @pytest.mark.parametrize("bad", ["fp8", ""])
    def test_cli_refuses_an_unknown_precision(self, tmp_path, capsys, bad):
        assert export_cli.main([str(tmp_path / "s.pt"), "--precision", bad]) == 2
        assert "--precision" in capsys.readouterr().err


class TestInt8Variants:
    """python -m nerdf.bench.int8_variants: every variant runs and is compared with fp32."""

    def test_variants_report_speed_and_error(self, tmp_path, capsys):
        from nerdf.bench import int8_variants

        export_student(_student(), tmp_path / "m.onnx", bench=False)
        assert int8_variants.main([str(tmp_path / "m.onnx"), "--rays", "512", "--threads", "1",
                                   "--repeats", "1"]) == 0
        result = json.loads(capsys.readouterr().out)
        row = result["threads"]["1"]
        assert set(row) == {"fp32", "s8_7bit", "s8_full", "s8_full_per_channel", "u8"}
        assert row["fp32"]["rgb_mean_abs"] == 0.0 and row["fp32"]["speedup"] == 1.0
        assert all(0 < v["speedup"] and v["rgb_mean_abs"] < 0.05 for v in row.values())
        assert result["cpu_flags"] == cpu.cpu_flags()
