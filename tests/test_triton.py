"""nerdf-export --triton: a model repository for Triton's onnxruntime backend, validated against
Triton's own ModelConfig schema (tritonclient's model_config_pb2) without a Triton server."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch
from google.protobuf import text_format

from helpers.scene_infos import ndc_scene
from nerdf.export import cli as export_cli
from nerdf.export.onnx_export import export_student
from nerdf.export.triton import TritonError, write_repository
from nerdf.train.checkpoint import build_checkpoint, save_checkpoint
from nerdf.train.student import Student, StudentConfig

model_config_pb2 = pytest.importorskip("tritonclient.grpc.model_config_pb2")
SMALL = dict(depth=2, width=32, n_fourier=4, n_points=4, n_samples=16, pe_freqs=4, sh_degrees=2)


def _config(folder):
    return text_format.Parse((folder / "config.pbtxt").read_text(), model_config_pb2.ModelConfig())


class TestRepository:
    """The layout, the config against Triton's schema, and the graph against the config."""

    def test_cli_writes_a_valid_repository(self, tmp_path, capsys):
        torch.manual_seed(0)
        student = Student(StudentConfig(**SMALL), ndc_scene())
        ckpt = tmp_path / "scene.pt"
        save_checkpoint(ckpt, build_checkpoint("student", {"type": "student",
                                                           **student.config.to_dict()},
                                               student.scene.to_dict(), student.state_dict()))
        repo = tmp_path / "repo"
        assert export_cli.main([str(ckpt), "--no-bench", "--triton", str(repo)]) == 0
        assert "triton: model repository entry" in capsys.readouterr().out
        folder = repo / "scene"
        assert sorted(str(p.relative_to(repo)) for p in repo.rglob("*")) == [
            "scene", "scene/1", "scene/1/model.onnx", "scene/config.pbtxt"]
        assert (folder / "1" / "model.onnx").read_bytes() == (tmp_path / "scene.onnx").read_bytes()

        cfg = _config(folder)          # parses with Triton's schema: no unknown field or typo
        assert cfg.name == "scene" and cfg.platform == "onnxruntime_onnx"
        assert cfg.max_batch_size > 0 and cfg.dynamic_batching.max_queue_delay_microseconds > 0
        assert all(0 < b <= cfg.max_batch_size for b in cfg.dynamic_batching.preferred_batch_size)
        assert cfg.instance_group[0].kind == model_config_pb2.ModelInstanceGroup.KIND_CPU
        fp32 = model_config_pb2.DataType.Value("TYPE_FP32")
        assert [(t.name, list(t.dims), t.data_type) for t in cfg.input] == [
            ("rays_o", [3], fp32), ("rays_d", [3], fp32)]
        outputs = {t.name: t for t in cfg.output}
        assert list(outputs["rgb"].dims) == [3]
        for scalar in ("depth", "opacity"):
            assert list(outputs[scalar].dims) == [1] and outputs[scalar].HasField("reshape")
            assert list(outputs[scalar].reshape.shape) == []

        # What Triton would do with a batch of B requests of n rays: one [B*n, 3] run.
        sess = ort.InferenceSession(str(folder / "1" / "model.onnx"),
                                    providers=["CPUExecutionProvider"])
        assert [i.name for i in sess.get_inputs()] == [t.name for t in cfg.input]
        rays = np.random.default_rng(0).normal(size=(2, 1000, 3)).astype(np.float32)
        dirs = rays.copy()
        dirs[..., 2] = -1.0
        got = sess.run(list(outputs), {"rays_o": rays.reshape(-1, 3) * 0.01,
                                       "rays_d": dirs.reshape(-1, 3)})
        for out, (name, t) in zip(got, outputs.items()):
            per_ray = list(t.reshape.shape) if t.HasField("reshape") else list(t.dims)
            assert list(out.shape) == [2000, *per_ray], name

    def test_frame_models_are_refused(self, tmp_path):
        torch.manual_seed(0)
        student = Student(StudentConfig(**SMALL, upsample=2), ndc_scene())
        export_student(student, tmp_path / "f.onnx", bench=False)
        with pytest.raises(TritonError, match="frame model"):
            write_repository(tmp_path / "f.onnx", tmp_path / "repo")
        assert not (tmp_path / "repo").exists() or not any((tmp_path / "repo").iterdir())

    def test_bad_name_and_name_without_repo(self, tmp_path, capsys):
        torch.manual_seed(0)
        export_student(Student(StudentConfig(**SMALL), ndc_scene()), tmp_path / "m.onnx",
                       bench=False)
        with pytest.raises(TritonError, match="name"):
            write_repository(tmp_path / "m.onnx", tmp_path / "repo", name="../escape")
        assert export_cli.main([str(tmp_path / "missing.pt"), "--triton-name", "x"]) == 2
        assert "--triton-name goes with --triton" in capsys.readouterr().err
