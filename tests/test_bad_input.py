"""Issue 7 bad input: the matrix of broken files against every entry point that reads them.

nerdf-data, nerdf-train, nerdf-export, nerdf-render and nerdf-serve each get the broken inputs
they read (model files, checkpoints, datasets, pose files) and must answer with exit code 2 and
one line ``PROG: error: ...`` naming the file and the field at fault (warnings may precede it),
no traceback (unless --debug), and no output file. Commands run in-process through their main();
tests/test_faults.py covers full disks and unwritable folders, tests/test_fuzz.py generated pose
documents, tests/test_serve.py malformed HTTP requests.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from helpers.builtin_scenes import TINY
from helpers.datasets import corrupt_png, make_blender, make_llff
from helpers.subprocess_faults import obey_permissions, run
from nerdf.app.cli_train import main as train_main
from nerdf.export.cli import main as export_main
from nerdf.runtime.cli_render import main as render_main
from nerdf.runtime.serve import main as serve_main
from nerdf.train.cli_data import main as data_main


def assert_bad_input(code: int, err: str, prog: str, *words: str,
                     info: tuple[str, ...] = ()) -> str:
    """Exit 2 and one error line (the last) containing every word; returns that line. Lines
    before it may only be warnings, or progress lines starting with one of ``info``."""
    assert code == 2, (code, err[-2000:])
    assert "Traceback" not in err, err[-2000:]
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith(f"{prog}: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], lines
    assert all(line.startswith((f"{prog}: warning:", *info)) for line in lines[:-1]), lines
    # Words are looked for with folders stripped from paths: a pytest folder named after the
    # test case must not supply them.
    message = re.sub(r"/[^\s:'\"]*/", "", errors[0])
    for word in words:
        assert word in message, (word, errors[0])
    return errors[0]


# --------------------------------------------------------------------------- model files


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    from helpers.scene_infos import ndc_scene
    from helpers.students import make_student
    from nerdf.export.onnx_export import export_student

    path = tmp_path_factory.mktemp("model") / "scene.onnx"
    export_student(make_student(ndc_scene()), path, bench=False)
    return path


def _with_metadata(src: Path, dst: Path, edit) -> Path:
    """A copy of the model whose metadata (decoded JSON values) ``edit`` changes in place."""
    m = onnx.load(str(src))
    meta = {p.key: json.loads(p.value) for p in m.metadata_props}
    edit(meta)
    del m.metadata_props[:]
    for key, value in meta.items():
        m.metadata_props.add(key=key, value=value if isinstance(value, _Raw) else json.dumps(value))
    onnx.save(m, str(dst))
    return dst


class _Raw(str):
    """A metadata value stored as given (not JSON-encoded)."""


def _foreign_graph(src: Path, dst: Path) -> Path:
    """Somebody else's graph (y = Identity(x)) carrying our metadata."""
    m = onnx.load(str(src))
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, 3])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "other", [x], [y])
    other = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    other.ir_version = m.ir_version
    for p in m.metadata_props:
        other.metadata_props.add(key=p.key, value=p.value)
    onnx.save(other, str(dst))
    return dst


def _scene_edit(**changes):
    def edit(meta):
        meta["scene"].update(changes)
    return edit


MODEL_CASES = {
    # name: (make(src, dst), words the error line must contain)
    "not onnx": (lambda s, d: d.write_bytes(b"\x08\x07 not a protobuf") and d, []),
    "empty file": (lambda s, d: d.write_bytes(b"") or d, []),
    "not ours": (lambda s, d: _with_metadata(s, d, lambda m: m.clear()), ["nerdf_format_version"]),
    "future version": (lambda s, d: _with_metadata(s, d, lambda m: m.update(
        nerdf_format_version=99)), ["nerdf_format_version", "99"]),
    "metadata not json": (lambda s, d: _with_metadata(s, d, lambda m: m.update(
        head=_Raw("{oops"))), ["'head'", "JSON"]),
    "unknown head": (lambda s, d: _with_metadata(s, d, lambda m: m.update(head="gan")),
                     ["head", "gan"]),
    "far before near": (lambda s, d: _with_metadata(s, d, _scene_edit(far=0.5)),
                        ["scene", "far"]),
    "background wrong type": (lambda s, d: _with_metadata(s, d, _scene_edit(background=5)),
                              ["scene", "background"]),
    "near wrong type": (lambda s, d: _with_metadata(s, d, _scene_edit(near="close")),
                        ["scene", "near"]),
    "scene not an object": (lambda s, d: _with_metadata(s, d, lambda m: m.update(scene=[1])),
                            ["scene"]),
    "bad default camera": (lambda s, d: _with_metadata(s, d, lambda m: m["scene"][
        "default_camera"].update(fx=-3.0)), ["default_camera", "fx"]),
    "foreign graph": (_foreign_graph, ["graph inputs"]),
}


def _model_commands(path: Path, tmp: Path) -> dict:
    pose = tmp / "pose.json"
    pose.write_text(json.dumps({"camera_to_world": np.eye(4).tolist()}))
    return {
        "nerdf-render": lambda: render_main([str(pose), "-m", str(path), "-o", str(tmp / "out")]),
        # An unbindable host: should the model ever be accepted, the test fails instead of
        # serving forever.
        "nerdf-serve": lambda: serve_main([str(path), "--host", "256.0.0.1", "--port", "0",
                                           "--quiet"]),
        "nerdf-data": lambda: data_main(["make-path", str(tmp / "out" / "path.json"), "--model",
                                         str(path)]),
    }


# --------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def student_ckpt(tmp_path_factory) -> Path:
    from helpers.scene_infos import ndc_scene
    from helpers.students import make_student, write_checkpoint

    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "good.pt", make_student(ndc_scene()))


def _truncated(good: Path, dst: Path) -> Path:
    data = good.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    return dst


def _resaved(good: Path, dst: Path, **changes) -> Path:
    data = torch.load(good, weights_only=True)
    data.update(changes)
    torch.save(data, dst)
    return dst


CHECKPOINT_CASES = {
    "truncated": (_truncated, ["not a readable nerdf checkpoint"]),
    "empty": (lambda g, d: d.write_bytes(b"") or d, ["not a readable nerdf checkpoint"]),
    "not a checkpoint": (lambda g, d: d.write_text("hello") and d, ["not a readable"]),
    "wrong version": (lambda g, d: _resaved(g, d, nerdf_checkpoint=99), ["version 99"]),
    "foreign torch file": (lambda g, d: torch.save({"weights": torch.zeros(2)}, d) or d,
                           ["not a nerdf checkpoint"]),
    "no state_dict": (lambda g, d: _drop(g, d, "state_dict"), ["'state_dict'"]),
}


def _drop(good: Path, dst: Path, key: str) -> Path:
    data = torch.load(good, weights_only=True)
    data.pop(key)
    torch.save(data, dst)
    return dst


def _builtin_args(scene_cache: Path) -> list[str]:
    return ["--cache", str(scene_cache), "--scene-views", str(TINY["n_views"]),
            "--scene-size", f"{TINY['width']}x{TINY['height']}", "--steps", "1", "--quiet"]


def _builtin_folder(scene_cache: Path) -> Path:
    from nerdf.train import builtin

    return builtin.builtin_dir(scene_cache, "forward", TINY["n_views"], TINY["width"],
                               TINY["height"], TINY["seed"])


# --------------------------------------------------------------------------- datasets


def _llff(root: Path) -> Path:
    make_llff(root)
    return root


DATASET_CASES = {
    # name: (break the dataset folder, words)
    "missing image": (lambda r: (r / "images" / "IMG_004.png").unlink(),
                      ["images", "9 images", "10 poses"]),
    "corrupt image": (lambda r: corrupt_png(r / "images" / "IMG_003.png"), ["IMG_003.png"]),
    "poses not npy": (lambda r: (r / "poses_bounds.npy").write_bytes(b"garbage"),
                      ["poses_bounds.npy"]),
    "nan pose": (lambda r: np.save(r / "poses_bounds.npy", np.full((10, 17), np.nan)),
                 ["poses_bounds.npy", "finite"]),
    "wrong pose shape": (lambda r: np.save(r / "poses_bounds.npy", np.ones((10, 16))),
                         ["poses_bounds.npy", "(N, 17)"]),
    "no dataset": (lambda r: [p.unlink() for p in r.rglob("*") if p.is_file()], ["data"]),
}


def _edit_blender(root: Path, edit) -> None:
    path = root / "transforms_train.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


# --------------------------------------------------------------------------- pose files


POSE_CASES = {
    "malformed json": ('{"camera_to_world": [', ["JSON"]),
    "top level list": ("[1, 2, 3]", ["JSON object"]),
    "wrong type": ('{"camera_to_world": "identity"}', ["camera_to_world", "a string"]),
    "wrong shape": ('{"camera_to_world": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}',
                    ["camera_to_world"]),
    "non-finite": ('{"camera_to_world": [[1, 0, 0, NaN], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}',
                   ["camera_to_world", "finite"]),
    "not orthonormal": ('{"camera_to_world": [[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], '
                        '[0, 0, 0, 1]]}', ["camera_to_world", "orthonormal"]),
    "zero focal": ('{"camera_to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],'
                   ' "fx": 0}', ["fx", "positive"]),
    "negative focal": ('{"cameras": [{"camera_to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],'
                       ' [0, 0, 0, 1]], "fy": -40}]}', ["frame 0", "fy", "positive"]),
    "absurd resolution": ('{"camera_to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], '
                          '[0, 0, 0, 1]], "width": 1000000000, "height": 10}',
                          ["width", "limit"]),
    "empty camera list": ('{"cameras": []}', ["cameras", "empty"]),
    "empty camera path": ('{"camera_path": [], "render_width": 32, "render_height": 24}',
                          ["camera_path", "empty"]),
    "empty blender frames": ('{"camera_angle_x": 0.8, "frames": []}', ["frames", "empty"]),
}


# --------------------------------------------------------------------------- the tests, a class per behaviour


class TestModelFiles:
    """Broken model files: one line naming the file, exit 2."""

    @pytest.mark.parametrize("case", list(MODEL_CASES))
    def test_model_files(self, model, tmp_path, capsys, case):
        make, words = MODEL_CASES[case]
        bad = make(model, tmp_path / "bad.onnx")
        for prog, command in _model_commands(bad, tmp_path).items():
            code = command()
            assert_bad_input(code, capsys.readouterr().err, prog, "bad.onnx", *words)
            assert not (tmp_path / "out").exists(), prog


class TestCheckpoints:
    """Broken or foreign checkpoints: one line naming the file, exit 2."""

    @pytest.mark.parametrize("case", list(CHECKPOINT_CASES))
    def test_checkpoints(self, student_ckpt, scene_cache, tmp_path, capsys, case):
        make, words = CHECKPOINT_CASES[case]
        bad = make(student_ckpt, tmp_path / "bad.pt")
        before = bad.read_bytes()
        commands = {
            "nerdf-export": lambda: export_main([str(bad), "-o", str(tmp_path / "m.onnx"),
                                                 "--no-bench"]),
            "nerdf-train": lambda: train_main(["student", "--teacher", str(bad), "--data",
                                               str(_builtin_folder(scene_cache)), "-o",
                                               str(tmp_path / "s.pt"), *_builtin_args(scene_cache)]),
        }
        for prog, command in commands.items():
            assert_bad_input(command(), capsys.readouterr().err, prog, "bad.pt", *words)
        # --resume from a broken checkpoint refuses it and leaves it as it was
        code = train_main(["student", "--scene", "builtin:forward", "-o", str(bad), "--resume",
                           *_builtin_args(scene_cache)])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-train", "bad.pt", *words)
        assert bad.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt"]

    def test_checkpoint_of_the_wrong_kind(self, student_ckpt, scene_cache, tmp_path, capsys):
        """A student given as --teacher, a student resumed as a teacher."""
        code = train_main(["student", "--teacher", str(student_ckpt), "--data",
                           str(_builtin_folder(scene_cache)), "-o", str(tmp_path / "s.pt"),
                           *_builtin_args(scene_cache)])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-train", "good.pt", "teacher",
                         "student")
        copy = tmp_path / "t.pt"
        copy.write_bytes(student_ckpt.read_bytes())
        code = train_main(["teacher", "builtin:forward", "-o", str(copy), "--resume",
                           *_builtin_args(scene_cache)])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-train", "t.pt", "teacher")
        assert copy.read_bytes() == student_ckpt.read_bytes()


class TestDatasets:
    """Broken datasets through the commands: one line naming the file and field."""

    @pytest.mark.parametrize("case", list(DATASET_CASES))
    def test_llff_datasets(self, tmp_path, capsys, case):
        root = _llff(tmp_path / "data")
        edit, words = DATASET_CASES[case]
        edit(root)
        code = train_main(["teacher", str(root), "-o", str(tmp_path / "t.pt"), "--steps", "1",
                           "--quiet"])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-train", *words)
        code = data_main(["make-path", str(tmp_path / "path.json"), "--data", str(root)])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-data", *words)
        assert not (tmp_path / "t.pt").exists() and not (tmp_path / "path.json").exists()

    @pytest.mark.parametrize("case, edit, words", [
        ("malformed json", lambda r: (r / "transforms_train.json").write_text('{"frames": [,]}'),
         ["transforms_train.json", "JSON"]),
        ("not orthonormal", lambda r: _edit_blender(r, lambda d: d["frames"][1].update(
            transform_matrix=np.diag([2.0, 2, 2, 1]).tolist())), ["transforms_train.json", "frame 1",
                                                         "orthonormal"]),
        ("non-finite angle", lambda r: (r / "transforms_train.json").write_text(
            (r / "transforms_train.json").read_text().replace('"camera_angle_x": 0.8',
                                                              '"camera_angle_x": NaN')),
         ["transforms_train.json", "camera_angle_x"]),
        ("image missing", lambda r: (r / "train" / "r_1.png").unlink(),
         ["transforms_train.json", "frame 1", "r_1"]),
    ])
    def test_blender_datasets(self, tmp_path, capsys, case, edit, words):
        root = tmp_path / "data"
        make_blender(root)
        edit(root)
        for argv, prog in ((["info", str(root)], "nerdf-data"),
                           (["teacher", str(root), "-o", str(tmp_path / "t.pt"), "--steps", "1",
                             "--quiet"], "nerdf-train")):
            main = data_main if prog == "nerdf-data" else train_main
            code = main(argv)
            err = capsys.readouterr().err
            if prog == "nerdf-data" and case == "image missing" and code == 0:
                continue  # info reads headers and poses only; the images are train's to read
            assert_bad_input(code, err, prog, *words)
        assert not (tmp_path / "t.pt").exists()

    def test_unreadable_image(self, tmp_path, unwritable):  # unwritable skips unless the drop works
        """An image the user may not read (mode 000): the child obeys file modes even as root."""
        root = _llff(tmp_path / "data")
        (root / "images" / "IMG_002.png").chmod(0o000)
        result = run(["nerdf.app.cli_train", "teacher", str(root), "-o", str(tmp_path / "t.pt"),
                      "--steps", "1", "--quiet"], preexec=obey_permissions)
        assert_bad_input(result.returncode, result.stderr, "nerdf-train", "IMG_002.png")
        assert not (tmp_path / "t.pt").exists()


class TestPoseFiles:
    """Broken pose files through nerdf-render."""

    @pytest.mark.parametrize("case", list(POSE_CASES))
    def test_pose_files_for_render(self, model, tmp_path, capsys, case):
        text, words = POSE_CASES[case]
        pose = tmp_path / "bad.json"
        pose.write_text(text)
        code = render_main([str(pose), "-m", str(model), "-o", str(tmp_path / "out"), "--quiet"])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-render", "bad.json", *words)
        assert not (tmp_path / "out").exists()


class TestArguments:
    """Bad arguments: refused before anything is written."""

    @pytest.mark.parametrize("args, words", [
        (["--views", "0"], ["n_views"]),
        (["--views", "-3"], ["n_views"]),
        (["--scene-size", "0x10"], ["width"]),
        (["--scene-size", "100000x100000"], ["width", "limit"]),  # was a MemoryError (exit 1)
        (["--scene-size", "big"], ["--scene-size"]),
        (["--samples", "0"], ["n_samples"]),
    ])
    def test_make_scene_arguments(self, tmp_path, capsys, args, words):
        """Refused before anything is written: no half-made scene folder."""
        out = tmp_path / "scene"
        code = data_main(["make-scene", str(out), "--rig", "forward", *args])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-data", *words)
        assert not out.exists()

    def test_train_absurd_builtin_scene_size(self, tmp_path, capsys):
        code = train_main(["student", "--scene", "builtin:forward", "--cache", str(tmp_path / "c"),
                           "--scene-size", "100000x100000", "-o", str(tmp_path / "s.pt"),
                           "--steps", "1", "--quiet"])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-train", "width", "limit",
                         info=("generating built-in",))
        assert not (tmp_path / "s.pt").exists()


class TestDebugAndFlags:
    """--debug tracebacks, and flags checked before a run starts."""

    def test_debug_shows_the_traceback(self, model, student_ckpt, tmp_path, capsys):
        """The same bad inputs with --debug: still exit 2, now with the traceback."""
        pose = tmp_path / "bad.json"
        pose.write_text("{")
        bad_ckpt = _truncated(student_ckpt, tmp_path / "bad.pt")
        runs = {
            "nerdf-render": lambda: render_main([str(pose), "-m", str(model), "-o",
                                                 str(tmp_path / "out"), "--debug"]),
            "nerdf-export": lambda: export_main([str(bad_ckpt), "--no-bench", "--debug"]),
            "nerdf-serve": lambda: serve_main([str(tmp_path / "none.onnx"), "--debug"]),
            "nerdf-data": lambda: data_main(["info", str(tmp_path / "none"), "--debug"]),
            "nerdf-train": lambda: train_main(["teacher", str(tmp_path / "none"), "-o",
                                               str(tmp_path / "t.pt"), "--debug", "--quiet"]),
        }
        for prog, command in runs.items():
            code = command()
            err = capsys.readouterr().err
            assert code == 2, (prog, err[-1000:])
            assert "Traceback (most recent call last)" in err, prog
            assert err.strip().splitlines()[-1].startswith(f"{prog}: error:"), (prog, err[-500:])

    @pytest.mark.parametrize("flags, words", [
        (["--teacher-cache", "32"], ("--teacher-cache", "ray bank", "--bank-max-uses")),
        (["--bank-max-uses", "0"], ("--bank-max-uses", "1..1000")),
        (["--bank-mb", "0"], ("--bank-mb", "> 0")),
        (["--mining", "1.5"], ("--mining", "0..1")),
        (["--finetune", "0.95"], ("--finetune", "0..0.9")),
        (["--finetune-teacher-every", "-1"], ("--finetune-teacher-every", ">= 0")),
        (["--teacher-threads", "0"], ("--teacher-threads", ">= 1")),
    ])
    def test_train_ray_bank_flags(self, tmp_path, capsys, flags, words):
        code = train_main(["student", "--scene", "builtin:forward", "--cache", str(tmp_path / "c"),
                           "-o", str(tmp_path / "s.pt"), "--steps", "1", "--quiet", *flags])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-train", *words)
        assert not (tmp_path / "s.pt").exists() and not (tmp_path / "c").exists()   # checked first

    def test_test_views_scores_an_evenly_spaced_subset(self, tmp_path, capsys):
        make_llff(tmp_path / "llff", n=24)   # LLFF holds out every 8th view: 0, 8, 16
        out = tmp_path / "t.pt"
        code = train_main(["teacher", str(tmp_path / "llff"), "-o", str(out), "--steps", "2",
                           "--test-views", "2", "--quiet", "--threads", "1"])
        assert code == 0, capsys.readouterr().err
        metrics = json.loads(out.with_name("t.pt.metrics.json").read_text())
        assert len(metrics["psnr_test_per_view"]) == 2
        code = train_main(["teacher", str(tmp_path / "llff"), "-o", str(out), "--steps", "2",
                           "--test-views", "0", "--quiet"])
        assert_bad_input(code, capsys.readouterr().err, "nerdf-train", "--test-views", ">= 1")
