"""nerdf-edge-bench on a capture with its teacher (the DATA --teacher vocabulary) and its bad
input: real commands, real onnxruntime sessions, a tiny scene and a few steps."""

from __future__ import annotations

import json

import pytest

from helpers.builtin_scenes import TINY as SCENE_TINY
from helpers.teachers import textured_teacher
from nerdf.bench.edge import REFINE_FRACTIONS, build_parser, views_scored
from nerdf.bench.edge import main as edge_main
from nerdf.runtime.model import NerdfModel
from nerdf.train.checkpoint import build_checkpoint, save_checkpoint

# Slow lane: the edge bench on a capture took 15 s.
pytestmark = pytest.mark.slow


@pytest.fixture()
def grid_teacher_file(tmp_path, tiny_forward):
    dataset, _ = tiny_forward
    teacher = textured_teacher(dataset.scene)
    path = tmp_path / "teacher.pt"
    save_checkpoint(path, build_checkpoint("teacher", dict(teacher.config),
                                           dataset.scene.to_dict(), teacher.state_dict()))
    return path


class TestCapture:
    def test_capture_with_its_teacher(self, tmp_path, grid_teacher_file, capsys):
        size = f"{SCENE_TINY['width']}x{SCENE_TINY['height']}"
        out = tmp_path / "edge"
        code = edge_main(["builtin:forward", "--teacher", str(grid_teacher_file), "-o", str(out),
                          "--frame-size", size, "--steps", "4", "--upsampler-steps", "2",
                          "--upsampler-args", "--texture 2", "--reference", "1x32", "--small", "1x16", "--upsample", "2",
                          "--grid", "planes", "--views", "1", "--repeats", "1",
                          "--threads", "1"])
        assert code == 0, capsys.readouterr().err
        data = json.loads((out / "edge.json").read_text())
        assert data["teacher"] == str(grid_teacher_file) and data["frame"] == size
        assert data["held_out_views"] == 1
        refined = [f"small_up2_refine{q:g}" for q in REFINE_FRACTIONS]
        assert set(data["points"]) == {f"{m}_{p}" for m in ("ref", "small", "small_up2", *refined)
                                       for p in ("fp32", "int8")}
        for q in REFINE_FRACTIONS:   # the x2 frame refined by the per-ray candidate
            point = data["points"][f"small_up2_refine{q:g}_int8"]
            assert point["refine_fraction"] == q and point["upsample"] == 2
            assert point["flops_per_pixel"] > data["points"]["small_up2_int8"]["flops_per_pixel"]
        for key, point in data["points"].items():
            assert point["fps"] > 0 and point["psnr"] > 5, key
        assert data["points"]["small_up2_fp32"]["upsample"] == 2
        frame_model = NerdfModel.open(out / "small_up2.onnx", threads=1)   # --upsampler-args
        assert frame_model.metadata["upsample"]["texture_channels"] == 2
        r = data["ratios"]
        assert r["edge_config"] in data["points"]
        assert r["edge_fps"] == data["points"][r["edge_config"]]["fps"]
        assert r["edge_psnr_loss_db"] == pytest.approx(
            data["points"]["ref_fp32"]["psnr"] - data["points"][r["edge_config"]]["psnr"])
        assert r["edge_psnr_loss_db"] <= 1.0
        assert data["machine"]["cpu_model"] and "cpu_flags" in data["machine"]
        cores = data["machine"]["physical_cores"]
        for row in data["thread_scaling_fps"].values():   # chunks at each count, ops beside
            want = {str(t) for t in range(1, cores + 1)} | {f"{t} ops" for t in range(2, cores + 1)}
            assert set(row) == want and all(v > 0 for v in row.values())
        assert "edge_fps" in capsys.readouterr().out


    def test_candidate_with_slab_colours_and_shaded_frames(self, tmp_path, grid_teacher_file,
                                                           capsys):
        """--small-args reach the candidate only; its frame model shades pixels with the slab
        colours (--upsampler-args "--shading-slabs K")."""
        size = f"{SCENE_TINY['width']}x{SCENE_TINY['height']}"
        out = tmp_path / "edge"
        code = edge_main(["builtin:forward", "--teacher", str(grid_teacher_file), "-o", str(out),
                          "--frame-size", size, "--steps", "3", "--upsampler-steps", "2",
                          "--small-args", "--vm-colour slabs --points 12",
                          "--student-args", "--points 12",
                          "--upsampler-args", "--shading-slabs 3", "--reference", "1x32",
                          "--small", "1x16", "--upsample", "2", "--grid", "vm", "--views", "1",
                          "--repeats", "1", "--threads", "1"])
        assert code == 0, capsys.readouterr().err
        ref = NerdfModel.open(out / "ref.onnx", threads=1).metadata["model"]["vm"]
        small = NerdfModel.open(out / "small.onnx", threads=1).metadata["model"]["vm"]
        assert ref.get("slab_colour_view") is None and small["slab_colour_view"] is not None
        frame = NerdfModel.open(out / "small_up2.onnx", threads=1)
        assert frame.metadata["upsample"]["shading_slabs"] == 3
        data = json.loads((out / "edge.json").read_text())
        assert all(p["fps"] > 0 and p["psnr"] > 5 for p in data["points"].values())


class TestViewsScored:
    """A capture's configurations are scored on all its held-out views unless told otherwise:
    on horns two views hid most of a frame model's loss (0.5 against 1.2 dB)."""

    @pytest.mark.parametrize("argv,want", [(["DATA", "--teacher", "T.pt"], None),
                                           ([], 2),
                                           (["DATA", "--teacher", "T.pt", "--views", "3"], 3)])
    def test_default_and_given(self, argv, want):
        args = build_parser().parse_args([*argv, "-o", "out"])
        assert views_scored(args) == want


class TestExceptions:
    def test_capture_without_teacher_refused(self, tmp_path, capsys):
        code = edge_main(["builtin:forward", "-o", str(tmp_path / "e")])
        assert code != 0
        assert "--teacher" in capsys.readouterr().err
        assert not (tmp_path / "e").exists()

    def test_missing_teacher_file_refused(self, tmp_path, capsys):
        code = edge_main(["builtin:forward", "--teacher", str(tmp_path / "no.pt"), "-o",
                          str(tmp_path / "e")])
        assert code != 0
        assert "no.pt" in capsys.readouterr().err

    @pytest.mark.parametrize("flag,value", [("--small", "2by128"), ("--reference", "0x64"),
                                            ("--minutes", "-1")])
    def test_bad_sizes_and_budget_refused(self, tmp_path, capsys, flag, value):
        code = edge_main(["-o", str(tmp_path / "e"), flag, value])
        assert code != 0
        assert flag in capsys.readouterr().err
