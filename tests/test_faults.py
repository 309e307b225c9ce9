"""Issue 7 faults: a full disk and an unwritable output folder, for every command that writes.

Each command runs as a real subprocess (``python -m ...``, as its console script would):

- full disk: RLIMIT_FSIZE in the child caps every file it writes (Python ignores SIGXFSZ, so an
  over-limit write fails with EFBIG exactly where a full disk fails with ENOSPC); it needs no
  root, no mount and no real disk to fill;
- unwritable folder: mode 0555. Root ignores modes, so for root the child drops
  CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH from its capability bounding set before exec; where
  that is impossible the tests skip (the folder would not really be unwritable).

Each must give exit code 2, exactly one ``PROG: error:`` line naming the output file (or folder),
no traceback, and leave the output folder byte-for-byte as it was: earlier outputs intact, no
partial or temp file.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from helpers.builtin_scenes import TINY
from helpers.subprocess_faults import file_size_limit, obey_permissions, run

# --------------------------------------------------------------------------- checks


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones too) with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def assert_clean_failure(result: subprocess.CompletedProcess, prog: str, *names: str) -> str:
    """Exit 2, one error line (the last; warnings may precede it) naming ``names``, no
    traceback. Returns the error line."""
    assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    lines = result.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith(f"{prog}: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], lines
    assert all(line.startswith(f"{prog}: warning:") for line in lines[:-1]), lines
    for name in names:
        assert name in errors[0], errors[0]
    return errors[0]


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny student checkpoint (what nerdf-export reads)."""
    from helpers.scene_infos import ndc_scene
    from helpers.students import make_student, write_checkpoint

    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "run.pt", make_student(ndc_scene()))


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    """A tiny exported model with a 32x24 default camera (what nerdf-render reads)."""
    from helpers.scene_infos import ndc_scene
    from helpers.students import make_student
    from nerdf.export.onnx_export import export_student

    path = tmp_path_factory.mktemp("model") / "scene.onnx"
    export_student(make_student(ndc_scene()), path, bench=False)
    return path


def pose_file(folder: Path, x: float = 0.0) -> Path:
    c2w = np.eye(4)
    c2w[0, 3] = x
    path = folder / f"pose_{x:g}.json"
    path.write_text(json.dumps({"camera_to_world": c2w.tolist()}))
    return path


def train_cmd(cache: Path, out: Path, steps: int, command: str = "student") -> list[str]:
    source = ["--scene", "builtin:forward"] if command == "student" else ["builtin:forward"]
    student = ["--depth", "2", "--width", "64", "--K", "6", "--points", "8", "--samples", "32",
               "--batch", "512", "--eval-every", "0", "--checkpoint-every", "25"]
    return ["nerdf.app.cli_train", command, *source, "--cache", str(cache),
            "--scene-views", str(TINY["n_views"]),
            "--scene-size", f"{TINY['width']}x{TINY['height']}", "-o", str(out),
            "--steps", str(steps), "--threads", "1", "--quiet",
            *(student if command == "student" else [])]


# --------------------------------------------------------------------------- nerdf-render


def _render(pose: Path, model: Path, out: Path, *extra: str) -> list[str]:
    return ["nerdf.runtime.cli_render", str(pose), "-m", str(model), "-o", str(out), "--quiet",
            *extra]


# --------------------------------------------------------------------------- the tests, a class per behaviour


@pytest.mark.slow  # subprocesses that train: 5 s each
class TestTrainFaults:
    """nerdf-train on a full disk or an unwritable folder: the earlier checkpoint survives."""

    @pytest.mark.slow
    def test_train_full_disk_keeps_the_earlier_checkpoint(self, scene_cache, tmp_path):
        out = tmp_path / "run" / "s.pt"
        first = run(train_cmd(scene_cache, out, 5))
        assert first.returncode == 0, first.stderr
        before = snapshot(out.parent)
        assert set(before) == {"s.pt", "s.pt.metrics.json"}
        # The checkpoint is ~600 kB: a 20 kB limit fails its first save, at step 25.
        result = run(train_cmd(scene_cache, out, 30), preexec=file_size_limit(20_000))
        line = assert_clean_failure(result, "nerdf-train", str(out))
        assert "disk full" in line and "unchanged" in line
        assert snapshot(out.parent) == before

    @pytest.mark.parametrize("command", ["student", "teacher"])
    def test_train_unwritable_folder_fails_before_training(self, scene_cache, unwritable, command):
        out = unwritable / "s.pt"
        # A budget of hours: only a check made up front can fail within the subprocess timeout.
        result = run(train_cmd(scene_cache, out, 10_000_000), preexec=obey_permissions, timeout=120)
        assert_clean_failure(result, "nerdf-train", str(out), "Permission denied")
        assert snapshot(unwritable) == {"earlier.txt": b"an earlier output\n"}


@pytest.mark.slow  # subprocesses that export: 5-7 s each
class TestExportFaults:
    """nerdf-export on a full disk or an unwritable folder: the earlier model survives."""

    def test_export_full_disk_keeps_the_earlier_model(self, checkpoint, model, tmp_path):
        folder = tmp_path / "out"
        folder.mkdir()
        (folder / "scene.onnx").write_bytes(model.read_bytes())  # an earlier export
        before = snapshot(folder)
        result = run(["nerdf.export.cli", str(checkpoint), "-o", str(folder / "scene.onnx"),
                      "--no-bench", "--int8"], preexec=file_size_limit(50_000))
        assert_clean_failure(result, "nerdf-export", str(folder / "scene.onnx"), "File too large")
        assert snapshot(folder) == before

    def test_export_unwritable_folder(self, checkpoint, unwritable):
        result = run(["nerdf.export.cli", str(checkpoint), "-o", str(unwritable / "scene.onnx"),
                      "--no-bench"], preexec=obey_permissions)
        assert_clean_failure(result, "nerdf-export", str(unwritable / "scene.onnx"),
                             "Permission denied")
        assert snapshot(unwritable) == {"earlier.txt": b"an earlier output\n"}


@pytest.mark.slow  # subprocesses: 2-3 s each
class TestRenderFaults:
    """nerdf-render on a full disk or an unwritable folder: earlier frames survive."""

    @pytest.mark.parametrize("fmt", ["png", "exr"])
    def test_render_full_disk_keeps_earlier_frames(self, model, tmp_path, fmt):
        out = tmp_path / "frames"
        size = ["--width", "128", "--height", "96", "--format", fmt, "--depth"]
        earlier = run(_render(pose_file(tmp_path, 0.0), model, out, *size))
        assert earlier.returncode == 0, earlier.stderr
        before = snapshot(out)
        assert set(before) == {f"frame_00000.{fmt}", "depth_00000.png"}
        # A 128x96 frame is several kB in either format; 1 kB cuts every one of them short. (The
        # PNG writer reports success on a short write: the runtime must notice by itself.)
        result = run(_render(pose_file(tmp_path, 0.05), model, out, *size),
                     preexec=file_size_limit(1000))
        assert_clean_failure(result, "nerdf-render", str(out / f"frame_00000.{fmt}"))
        assert snapshot(out) == before

    def test_render_unwritable_folder(self, model, tmp_path, unwritable):
        pose = pose_file(tmp_path)
        result = run(_render(pose, model, unwritable), preexec=obey_permissions)
        assert_clean_failure(result, "nerdf-render", str(unwritable / "frame_00000.png"),
                             "Permission denied")
        result = run(_render(pose, model, unwritable / "new"), preexec=obey_permissions)
        assert_clean_failure(result, "nerdf-render", str(unwritable / "new"), "Permission denied")
        assert snapshot(unwritable) == {"earlier.txt": b"an earlier output\n"}


@pytest.mark.slow  # subprocesses: 2-3 s each
class TestDataFaults:
    """nerdf-data make-path on a full disk or an unwritable folder."""

    def test_make_path_full_disk_and_unwritable_folder(self, model, tmp_path, unwritable):
        out = tmp_path / "paths" / "camera_path.json"
        out.parent.mkdir()
        cmd = lambda o, n: ["nerdf.train.cli_data", "make-path", str(o), "--model", str(model),
                            "--frames", str(n)]
        assert run(cmd(out, 4)).returncode == 0
        before = snapshot(out.parent)
        result = run(cmd(out, 400), preexec=file_size_limit(4000))  # ~250 bytes a frame
        assert_clean_failure(result, "nerdf-data", str(out), "File too large")
        assert snapshot(out.parent) == before
        result = run(cmd(unwritable / "camera_path.json", 4), preexec=obey_permissions)
        assert_clean_failure(result, "nerdf-data", str(unwritable / "camera_path.json"),
                             "Permission denied")
        assert snapshot(unwritable) == {"earlier.txt": b"an earlier output\n"}


def no_temp_files(folder: Path) -> list[str]:
    """Every file or folder under ``folder`` that looks like a writer's leftover: hidden (the
    runtime.files temp names start with a dot), *.tmp*, *.partial."""
    return [str(p.relative_to(folder)) for p in folder.rglob("*")
            if p.name.startswith(".") or ".tmp" in p.name or ".partial" in p.name]


@pytest.mark.slow  # one main job that stops at its teacher: about 15 s
class TestPipelineFaults:
    """nerdf-pipeline on a full disk: one error line naming the file, no temp file anywhere in its
    output folder, and every file it did write is whole (parses)."""

    def test_main_job_full_disk_names_the_file_and_leaves_no_partial_file(self, tmp_path):
        out = tmp_path / "run"
        # 20 kB: the built-in scene's files fit (each under 10 kB), the teacher's checkpoint
        # (hundreds of kB) is the first write that cannot.
        result = run(["nerdf.app.main_job", "--out", str(out), "--views", "10", "--scene-size",
                      "48x36", "--teacher-minutes", "0.05", "--student-minutes", "0.05",
                      "--depth", "2", "--width", "64", "--path-frames", "3", "--threads", "1",
                      "--frame-factors", "none"], preexec=file_size_limit(20_000))
        # Its progress lines come first (the main job logs each stage); then one error line.
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
        errors = [ln for ln in result.stderr.splitlines() if ln.startswith("nerdf-pipeline: error:")]
        assert len(errors) == 1 and result.stderr.strip().splitlines()[-1] == errors[0]
        assert str(out / "teacher.pt") in errors[0] and "unchanged" in errors[0]
        assert no_temp_files(out) == []
        written = [p for p in out.rglob("*") if p.is_file()]
        assert written and not (out / "teacher.pt").exists()
        from nerdf.runtime.images import read_image

        for path in written:   # each one whole: it parses
            if path.suffix == ".png":
                assert read_image(path).shape[:2] == (36, 48), path
            elif path.suffix == ".npy":
                np.load(path)
            elif path.suffix == ".npz":
                np.load(path).files
            elif path.suffix == ".json":
                json.loads(path.read_text())


class TestAtomicWriters:
    """The checkpoint writer in-process: errors name the target, temp files are cleaned up."""

    def test_checkpoint_write_errors_name_the_target_and_clean_up(self, tmp_path, monkeypatch):
        """save_checkpoint / write_json / check_writable in-process: what the CLIs report."""
        import torch

        from nerdf.train import checkpoint as ck

        target = tmp_path / "c.pt"
        ck.save_checkpoint(target, {"kind": "student", "model": {}, "scene": {}, "state_dict": {}})
        good = target.read_bytes()

        def failing_save(obj, fh):
            fh.write(b"PK partial")
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 10")

        monkeypatch.setattr(torch, "save", failing_save)
        with pytest.raises(ck.CheckpointWriteError, match=r"c\.pt: cannot write.*after 10 bytes"):
            ck.save_checkpoint(target, {"kind": "student"})
        assert target.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]

        with pytest.raises(ck.CheckpointWriteError, match="is a folder"):
            ck.check_writable(tmp_path)
        (tmp_path / "file").write_text("")
        with pytest.raises(ck.CheckpointWriteError, match=r"x\.pt: cannot write to the folder"):
            ck.check_writable(tmp_path / "file" / "x.pt")
        ck.check_writable(tmp_path / "new" / "x.pt")  # creates the folder, leaves nothing in it
        assert list((tmp_path / "new").iterdir()) == []

    def test_save_removes_temp_files_of_killed_saves_only(self, tmp_path):
        from nerdf.train.checkpoint import save_checkpoint, write_json

        debris = [".c.pt.ab3_x9qz.tmp", ".c.pt.metrics.json.k2j4h5g6.tmp"]
        keep = [".c.pt.notes", "c.pt.tmp", ".d.pt.ab3_x9qz.tmp", ".c.pt.toolongname.tmp"]
        for name in debris + keep:
            (tmp_path / name).write_text("x")
        save_checkpoint(tmp_path / "c.pt", {"kind": "student", "model": {}, "scene": {},
                                            "state_dict": {}})
        write_json(tmp_path / "c.pt.metrics.json", {"psnr": 1.0})
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep + ["c.pt",
                                                                            "c.pt.metrics.json"])
        assert json.loads((tmp_path / "c.pt.metrics.json").read_text()) == {"psnr": 1.0}


@pytest.mark.slow  # subprocesses, one full-disk scene: 4-13 s each
class TestMakeSceneAllOrNothing:
    """nerdf-data make-scene on a full disk: no partial scene folder, an earlier scene kept."""

    def test_full_disk_leaves_no_partial_scene(self, tmp_path):
        out = tmp_path / "scene"
        cmd = lambda n: ["nerdf.train.cli_data", "make-scene", "-o", str(out), "--rig", "orbit",
                         "--views", str(n), "--scene-size", "16x12", "--samples", "32"]
        result = run(cmd(3), preexec=file_size_limit(600))   # the first PNG is over 600 bytes
        assert result.returncode != 0 and "Traceback" not in result.stderr, result.stderr
        assert sorted(p.name for p in tmp_path.iterdir()) == [], list(tmp_path.iterdir())
        assert run(cmd(3)).returncode == 0
        before = snapshot(out)
        result = run(cmd(6), preexec=file_size_limit(600))
        assert result.returncode != 0 and "Traceback" not in result.stderr
        assert snapshot(out) == before                          # the earlier scene, untouched
        assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]

    def test_both_rigs_or_neither(self, tmp_path):
        out = tmp_path / "scenes"
        (out / "orbit").mkdir(parents=True)
        (out / "orbit" / "mine.txt").write_text("not a scene")   # the second rig must fail
        result = run(["nerdf.train.cli_data", "make-scene", "-o", str(out), "--rig", "both",
                      "--views", "3", "--scene-size", "16x12", "--samples", "32"])
        assert result.returncode == 2 and "not a built-in scene folder" in result.stderr
        assert not (out / "forward").exists()                   # the first rig was undone
        assert sorted(p.name for p in out.iterdir()) == ["orbit"]

    def test_refuses_a_folder_that_is_not_a_scene(self, tmp_path):
        (tmp_path / "notes.txt").write_text("mine")
        result = run(["nerdf.train.cli_data", "make-scene", "-o", str(tmp_path), "--rig",
                      "forward", "--views", "2", "--scene-size", "16x12", "--samples", "16"])
        assert result.returncode == 2 and "not a built-in scene folder" in result.stderr
        assert (tmp_path / "notes.txt").read_text() == "mine"
