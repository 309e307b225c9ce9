"""The main job end to end on a tiny built-in scene, as the README's first command runs it."""

import json
import math
import subprocess
import sys

import pytest

# Slow lane: each pipeline run is a subprocess that trains (4-6 s each, 30 s here).
pytestmark = pytest.mark.slow


def run_main_job(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """``nerdf-pipeline ARGS`` in a fresh interpreter, output captured."""
    return subprocess.run([sys.executable, "-m", "nerdf.app.main_job", *args],
                          capture_output=True, text=True, timeout=timeout)


KEYS = ("teacher_psnr", "student_psnr_torch", "student_psnr_onnx", "parity_max_abs", "fps_onnx",
        "frame_size", "provider", "minutes")


@pytest.mark.slow
def test_pipeline_writes_summary_and_frames(tmp_path):
    out = tmp_path / "demo"
    result = run_main_job(
        "--out", str(out), "--views", "10", "--scene-size", "48x36", "--teacher-minutes", "0.2",
        "--student-minutes", "0.2", "--depth", "2", "--width", "64", "--path-frames", "3",
        "--threads", "1", "--bank-max-uses", "4", "--frame-factors", "2", "--target-size",
        "48x36", "--target-fps", "1e9", "--max-ship-loss", "100")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    for key in KEYS:
        assert key in summary, key
    assert summary["parity_max_abs"] <= 1e-4
    # the main job's planes: one 256^2 level unless told otherwise
    assert (summary["student"]["grid_res"], summary["student"]["grid_levels"],
            summary["student"]["n_samples"]) == (256, 1, 32)
    # and the last 35% of the student's budget on the training photos
    student_metrics = json.loads((out / "student.pt.metrics.json").read_text())
    assert 0 < student_metrics["finetune_steps"] < student_metrics["steps"]
    assert summary["frame_size"] == [48, 36]
    assert summary["provider"] == "CPUExecutionProvider"
    assert all(math.isfinite(summary[k]) for k in ("teacher_psnr", "student_psnr_onnx", "fps_onnx"))
    # What ships: no candidate reaches 1e9 FPS, so the fastest of the full-resolution student
    # and its x2 frame model; scene.onnx is that graph, the full one stays beside it.
    shipping = summary["shipped"]
    cands = shipping["candidates"]
    assert set(cands) == {"full", "x2"} and shipping["target_size"] == [48, 36]
    assert all(c["fps"] > 0 and math.isfinite(c["psnr"]) for c in cands.values())
    assert shipping["shipped"] == max(cands, key=lambda k: cands[k]["fps"])
    assert "none reaches" in shipping["rule"]
    from nerdf.runtime.model import NerdfModel
    assert NerdfModel.open(out / "scene.onnx").upsample == cands[shipping["shipped"]]["upsample"]
    assert NerdfModel.open(out / "scene_full.onnx").upsample == 1
    # torch and onnxruntime renders of the same full-resolution student agree closely (the
    # shipping score reads the same held-out views, this scene has fewer than four)
    assert shipping["score_views"] == len(list((out / "frames" / "test").glob("*.png")))
    assert abs(summary["student_psnr_torch"] - cands["full"]["psnr"]) < 0.05
    assert len(list((out / "frames" / "path").glob("frame_*.png"))) == 3
    assert (out / "scene.onnx").is_file() and (out / "camera_path.json").is_file()
    assert "1/5" in result.stderr and "5/5" in result.stderr  # progress is shown
    # The camera path as an H.264 mp4 at the path's fps (PyAV comes with the train extra).
    import av

    path_fps = json.loads((out / "camera_path.json").read_text())["fps"]
    with av.open(str(out / "camera_path.mp4")) as container:
        stream = container.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        assert stream.codec_context.name == "h264" and float(stream.average_rate) == path_fps
    assert len(frames) == 3 and frames[0].shape == (36, 48, 3)


@pytest.mark.slow
def test_pipeline_with_the_teachers_tables(tmp_path):
    # --grid vm: the student copies the teacher the main job just trained, and exports.
    out = tmp_path / "vm"
    result = run_main_job(
        "--out", str(out), "--views", "10", "--scene-size", "32x24", "--teacher-minutes", "0.15",
        "--student-minutes", "0.15", "--depth", "2", "--width", "32", "--path-frames", "2",
        "--threads", "1", "--grid", "vm", "--frame-factors", "none")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parity_max_abs"] <= 1e-4
    # No frame models asked for: the full-resolution student is the one candidate shipped.
    assert summary["shipped"]["shipped"] == "full" and set(summary["shipped"]["candidates"]) == {"full"}
    assert abs(summary["student_psnr_torch"] - summary["student_psnr_onnx"]) < 0.05
    ckpt = json.loads((out / "student.pt.metrics.json").read_text())["config"]["student"]
    assert ckpt["grid"] == "vm" and ckpt["vm"]["features"] == "surface"
    assert ckpt["grid_lr_scale"] == 0.0


@pytest.mark.slow
def test_pipeline_ships_frame_models_shaded_with_slab_colours(tmp_path):
    # --vm-colour slabs: the student bakes each slab's colour beside the integral, and its
    # frame-model candidates shade every pixel with their block's K slabs.
    out = tmp_path / "slabs"
    result = run_main_job(
        "--out", str(out), "--views", "10", "--scene-size", "32x24", "--teacher-minutes", "0.15",
        "--student-minutes", "0.15", "--depth", "2", "--width", "32", "--path-frames", "2",
        "--threads", "1", "--grid", "vm", "--vm-colour", "slabs", "--shading-slabs", "2",
        "--frame-factors", "2", "--target-size", "32x24", "--target-fps", "1e9",
        "--max-ship-loss", "100")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parity_max_abs"] <= 1e-4
    assert summary["student"]["vm"]["slab_colour_view"] is not None
    assert summary["student"]["vm"]["density_integral"] == summary["student"]["n_points"]
    cands = summary["shipped"]["candidates"]
    assert set(cands) == {"full", "x2"}
    assert (cands["x2"]["shading_slabs"], cands["full"]["shading_slabs"]) == (2, 0)
    assert all(c["fps"] > 0 and math.isfinite(c["psnr"]) for c in cands.values())
    import torch

    frame = torch.load(out / "student_x2.pt", weights_only=True)["model"]
    assert (frame["upsample"], frame["upsample_shading_slabs"]) == (2, 2)
    from nerdf.runtime.model import NerdfModel
    assert NerdfModel.open(out / "scene_x2.onnx").upsample == 2
    assert "pixels shaded with 2 slabs" in result.stderr


@pytest.mark.slow
def test_pipeline_on_a_folder_of_photos(tmp_path):
    """Photos without poses -> structure from motion -> teacher -> student -> ONNX -> frames and
    an mp4, with the built-in job's summary.json plus where the data came from."""
    pytest.importorskip("pycolmap")
    from nerdf.train.scenes import make_scene

    make_scene(tmp_path / "scene", rig="forward", n_views=12, width=192, height=144, seed=1,
               n_samples=512)
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in (tmp_path / "scene" / "images").iterdir():
        (photos / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "run"
    result = run_main_job(
        str(photos), "-o", str(out), "--camera-model", "SIMPLE_PINHOLE", "--teacher-minutes",
        "0.2", "--student-minutes", "0.2", "--depth", "2", "--width", "64", "--path-frames", "3",
        "--threads", "1", "--test-views", "2")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    for key in KEYS:
        assert key in summary, key
    assert summary["data"]["kind"] == "photos" and summary["data"]["format"] == "llff"
    assert summary["data"]["sfm"]["registered"] >= 10
    assert summary["frame_size"] == [192, 144]
    assert summary["outputs"]["video"] == "camera_path.mp4" and (out / "camera_path.mp4").is_file()
    assert len(list((out / "frames" / "test").glob("view_*.png"))) == 2
    assert (out / "sfm" / "poses_bounds.npy").is_file()


@pytest.mark.parametrize("flags,message", [(["--frame-factors", "5"], "--frame-factors"),
                                           (["--frame-factors", "two"], "--frame-factors"),
                                           (["--target-size", "big"], "--target-size"),
                                           (["--target-fps", "0"], "--target-fps"),
                                           (["--max-ship-loss", "-1"], "--max-ship-loss"),
                                           (["--grid-res", "1"], "--grid-res"),
                                           (["--grid-levels", "0"], "--grid-levels"),
                                           (["--samples", "1"], "--samples"),
                                           (["--finetune", "0.95"], "--finetune"),
                                           (["--finetune-teacher-every", "-1"],
                                            "--finetune-teacher-every"),
                                           (["--bank-max-uses", "0"], "--bank-max-uses"),
                                           (["--vm-colour", "slabs"], "--grid vm"),
                                           (["--shading-slabs", "4"], "--vm-colour slabs"),
                                           (["--grid", "vm", "--vm-colour", "slabs",
                                             "--shading-slabs", "-1"], "--shading-slabs")])
def test_pipeline_bad_shipping_flags_refused_before_training(tmp_path, flags, message):
    result = run_main_job("-o", str(tmp_path / "run"), *flags, timeout=120)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "run" / "teacher.pt").exists()


def test_pipeline_bad_data_is_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    result = run_main_job(str(tmp_path / "empty"), "-o", str(tmp_path / "run"))
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().count("\n") == 0 and "no dataset found" in result.stderr


@pytest.mark.parametrize("kind, width, source, expected", [
    # a forward-facing capture at LLFF's factor 8 or wider: the short-budget grid, not the
    # grid teacher's own default (576, sized for 30 CPU-minutes)
    ("ndc", 504, "data", {"res_init": [128, 128, 64], "res_final": [448, 448, 224]}),
    ("ndc", 1008, "data", {"res_init": [128, 128, 64], "res_final": [448, 448, 224]}),
    # narrower: scaled with its width, never below the built-in scene's grid
    ("ndc", 252, "data", {"res_init": [64, 64, 32], "res_final": [224, 224, 112]}),
    ("ndc", 32, "data", {"res_init": [48, 48, 24], "res_final": [128, 128, 64]}),
    ("bounded", 800, "data", None),
    ("ndc", 128, "builtin", {"res_init": [48, 48, 24], "res_final": [128, 128, 64]}),
])
def test_the_main_jobs_teacher_grid_is_sized_for_its_short_budget(kind, width, source, expected):
    from types import SimpleNamespace

    from nerdf.app.main_job import _teacher_config
    from nerdf.train.grid_teacher import SCENE_DEFAULTS

    dataset = SimpleNamespace(scene=SimpleNamespace(kind=kind), width=width)
    assert _teacher_config(dataset, {"kind": source}) == expected
    assert SCENE_DEFAULTS["ndc"]["res_final"] == [576, 576, 224]     # what it departs from
