"""Issue 7 security: no file nerdf reads can run code.

A pickle whose unpickling would run a command (it creates a marker file) is planted where every
loader and command reads checkpoints or arrays; each must refuse it with its normal bad-input
error, and the marker must not exist afterwards. A static scan pins the rule for code added
later: torch.load only with weights_only=True, no pickle module loads, no allow_pickle=True.
"""

from __future__ import annotations

import ast
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers.builtin_scenes import TINY

ROOT = Path(__file__).resolve().parents[1]
SOURCE_DIRS = ("runtime", "train", "export", "scripts")


class RunsCode:
    """Unpickling this runs ``touch MARKER`` (os.system is pickled by reference)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def evil_checkpoint(path: Path, marker: Path, kind: str = "student") -> Path:
    """A checkpoint with every field nerdf expects, plus the payload inside its metrics."""
    from helpers.scene_infos import ndc_scene
    from helpers.students import make_student

    student = make_student(ndc_scene())
    torch.save({"nerdf_checkpoint": 1, "kind": kind,
                "model": {"type": "student" if kind == "student" else "nerf",
                          **student.config.to_dict()},
                "scene": student.scene.to_dict(), "state_dict": student.state_dict(),
                "optimizer": None, "step": 1, "metrics": {"note": RunsCode(marker)}}, path)
    return path


@pytest.fixture
def marker(tmp_path) -> Path:
    path = tmp_path / "code-ran"
    yield path
    assert not path.exists(), "the pickled payload ran"


class TestPayloadIsReal:
    """Control: the planted payload does run code when unpickled unsafely."""

    def test_the_payload_really_runs_code_when_unpickled(self, tmp_path, marker):
        """Control: without weights_only the planted file does run its command, so the refusals
        below are refusals, not a harmless payload."""
        evil = evil_checkpoint(tmp_path / "evil.pt", tmp_path / "control")
        torch.load(evil, weights_only=False)
        assert (tmp_path / "control").exists()


class TestLoadersRefusePickles:
    """Checkpoint, pose and dataset loaders refuse the payload, naming the file."""

    def test_checkpoint_loaders_refuse(self, tmp_path, marker):
        from nerdf.train.checkpoint import CheckpointError, load_checkpoint
        from nerdf.train.distill import load_student
        from nerdf.train.teachers import load_teacher

        evil = evil_checkpoint(tmp_path / "evil.pt", marker)
        for load in (load_checkpoint, load_student, load_teacher):
            with pytest.raises(CheckpointError, match="evil.pt"):
                load(evil)
        teacher = evil_checkpoint(tmp_path / "teacher.pt", marker, kind="teacher")
        with pytest.raises(CheckpointError, match="teacher.pt"):
            load_teacher(teacher)

    def test_pose_and_dataset_arrays_refuse_pickles(self, tmp_path, marker):
        """poses_bounds.npy is read with allow_pickle=False by the runtime and the dataset loader."""
        from nerdf.runtime.poses import PoseError, load_poses
        from nerdf.train.dataset_plan import DatasetError
        from nerdf.train.datasets import load_dataset

        folder = tmp_path / "llff"
        (folder / "images").mkdir(parents=True)
        np.save(folder / "poses_bounds.npy", np.array([RunsCode(marker)] * 3, dtype=object),
                allow_pickle=True)
        with pytest.raises(PoseError, match="poses_bounds.npy"):
            load_poses(folder / "poses_bounds.npy")
        with pytest.raises(DatasetError, match="poses_bounds.npy"):
            load_dataset(folder)


def _one_error_line(captured: str, prog: str, name: str) -> None:
    lines = captured.strip().splitlines()
    assert lines and lines[-1].startswith(f"{prog}: error:") and name in lines[-1], lines
    assert "Traceback" not in captured


class TestCommandsRefusePickles:
    """nerdf-export and nerdf-train refuse it: exit 2, one error line, nothing written."""

    def test_nerdf_export_refuses(self, tmp_path, marker, capsys):
        from nerdf.export.cli import main

        evil = evil_checkpoint(tmp_path / "evil.pt", marker)
        assert main([str(evil), "-o", str(tmp_path / "m.onnx"), "--no-bench"]) == 2
        _one_error_line(capsys.readouterr().err, "nerdf-export", "evil.pt")
        assert not (tmp_path / "m.onnx").exists()

    @pytest.mark.parametrize("how", ["student --teacher", "student --resume", "teacher --resume"])
    def test_nerdf_train_refuses(self, scene_cache, tmp_path, marker, capsys, how):
        from nerdf.app.cli_train import main
        from nerdf.train import builtin

        scene = ["--cache", str(scene_cache), "--scene-views", str(TINY["n_views"]),
                 "--scene-size", f"{TINY['width']}x{TINY['height']}", "--steps", "1", "--quiet"]
        command, option = how.split()
        evil = evil_checkpoint(tmp_path / "evil.pt", marker,
                               kind="teacher" if command == "teacher" or option == "--teacher"
                               else "student")
        if option == "--teacher":
            data = builtin.builtin_dir(scene_cache, "forward", TINY["n_views"], TINY["width"],
                                       TINY["height"], TINY["seed"])
            argv = ["student", "--teacher", str(evil), "--data", str(data),
                    "-o", str(tmp_path / "s.pt"), *scene]
        elif command == "student":
            argv = ["student", "--scene", "builtin:forward", "-o", str(evil), "--resume", *scene]
        else:
            argv = ["teacher", "builtin:forward", "-o", str(evil), "--resume", *scene]
        before = evil.read_bytes()
        assert main(argv) == 2
        _one_error_line(capsys.readouterr().err, "nerdf-train", "evil.pt")
        assert evil.read_bytes() == before  # --resume did not overwrite the file it refused
        assert not (tmp_path / "s.pt").exists()


# --------------------------------------------------------------------------- static rule


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            yield node


def _name(func: ast.expr) -> str:
    """Dotted name of a called function (``torch.load``, ``np.load``, ``load``)."""
    parts = []
    while isinstance(func, ast.Attribute):
        parts.append(func.attr)
        func = func.value
    if isinstance(func, ast.Name):
        parts.append(func.id)
    return ".".join(reversed(parts))


def _keyword(call: ast.Call, name: str):
    for kw in call.keywords:
        if kw.arg == name:
            return kw.value.value if isinstance(kw.value, ast.Constant) else kw.value
    return None


def unsafe_loads(source: str) -> list[str]:
    """Calls in ``source`` that could unpickle data: a torch.load without weights_only=True,
    any pickle / dill / joblib load, a np.load with allow_pickle=True."""
    bad = []
    for call in _calls(ast.parse(source)):
        name = _name(call.func)
        if name.endswith("torch.load") and _keyword(call, "weights_only") is not True:
            bad.append(f"line {call.lineno}: {name} without weights_only=True")
        elif name.split(".")[0] in ("pickle", "cPickle", "dill", "joblib") and \
                name.split(".")[-1] in ("load", "loads", "Unpickler"):
            bad.append(f"line {call.lineno}: {name}")
        elif name.split(".")[-1] == "load" and name.split(".")[0] in ("np", "numpy") and \
                _keyword(call, "allow_pickle") is not False and \
                _keyword(call, "allow_pickle") is not None:
            bad.append(f"line {call.lineno}: {name} with allow_pickle={_keyword(call, 'allow_pickle')}")
    return bad


class TestStaticScan:
    """The scan finds unsafe loads, and no source file has one."""

    def test_the_scan_finds_unsafe_loads(self):
        source = ("import torch, pickle, numpy as np\n"
                  "torch.load(p)\n"
                  "torch.load(p, weights_only=False)\n"
                  "torch.load(p, map_location='cpu', weights_only=True)\n"
                  "pickle.loads(b)\n"
                  "np.load(p, allow_pickle=True)\n"
                  "np.load(p)\n"
                  "np.load(p, allow_pickle=False)\n")
        assert [line.split(":")[0] for line in unsafe_loads(source)] == [
            "line 2", "line 3", "line 5", "line 6"]

    def test_no_source_file_can_unpickle(self):
        files = sorted(p for d in SOURCE_DIRS for p in (ROOT / d).rglob("*.py"))
        assert len(files) > 20
        found = {str(p.relative_to(ROOT)): unsafe_loads(p.read_text()) for p in files}
        assert not {k: v for k, v in found.items() if v}
