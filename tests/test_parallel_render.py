"""Chunk-parallel rendering (NerdfModel.open(parallel="chunks")): several one-thread
onnxruntime calls at once on parts of a frame give exactly the frame one call at a time gives,
for per-ray and frame models, and for concurrent renders of one model."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from helpers.scene_infos import ndc_scene
from helpers.students import TINY, frame_student
from nerdf.export import onnx_export as ox
from nerdf.export.rays import parity_rays, scene_camera
from nerdf.runtime.model import NerdfModel
from nerdf.train.student import Student, StudentConfig


@pytest.fixture(scope="module")
def graphs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("parallel")
    torch.manual_seed(0)
    per_ray = Student(StudentConfig(**TINY), ndc_scene()).eval()
    with torch.no_grad():
        per_ray.mlp.out.weight.mul_(8.0)   # outputs that vary from ray to ray
    ox.export_student(per_ray, folder / "rays.onnx", bench=False)
    ox.export_student(frame_student(4), folder / "frame.onnx", bench=False)
    return folder / "rays.onnx", folder / "frame.onnx"


def _camera(model: NerdfModel, w: int = 37, h: int = 29):
    return (model.default_camera or scene_camera(model.scene)).resized(w, h)


class TestEquality:
    @pytest.mark.parametrize("which", [0, 1], ids=["per-ray", "frame"])
    def test_chunks_render_the_same_frame(self, graphs, which):
        ops = NerdfModel.open(graphs[which], threads=1)
        chunks = NerdfModel.open(graphs[which], threads=3, parallel="chunks")
        assert ops.workers == 1 and chunks.workers == 3
        cam = _camera(ops)
        for chunk in (64, 100000):   # many chunks, and one frame split only by the workers
            a, b = ops.render_camera(cam, chunk=chunk), chunks.render_camera(cam, chunk=chunk)
            for key in ("rgb", "depth", "opacity"):
                assert a[key].shape == b[key].shape
                np.testing.assert_array_equal(a[key], b[key])
        assert a["rgb"].std() > 0.01

    def test_render_rays_the_same(self, graphs):
        ops = NerdfModel.open(graphs[0], threads=1)
        chunks = NerdfModel.open(graphs[0], threads=2, parallel="chunks")
        o, d = parity_rays(ops.scene, 1001, seed=3)
        a, b = ops.render_rays(o, d, chunk=128), chunks.render_rays(o, d, chunk=128)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])

    def test_concurrent_renders_of_one_model(self, graphs):
        model = NerdfModel.open(graphs[1], threads=2, parallel="chunks")
        cams = [_camera(model, 33 + 4 * i, 25 + 2 * i) for i in range(4)]
        want = [NerdfModel.open(graphs[1], threads=1).render_camera(c)["rgb"] for c in cams]
        got = [None] * len(cams)

        def render(i):
            got[i] = model.render_camera(cams[i], chunk=200)["rgb"]
        threads = [threading.Thread(target=render, args=(i,)) for i in range(len(cams))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for a, b in zip(want, got):
            np.testing.assert_array_equal(a, b)


class TestChoice:
    def test_auto_is_chunks_for_per_ray_models_with_several_cpu_threads(self, graphs):
        assert NerdfModel.open(graphs[0], threads=2).workers == 2
        assert NerdfModel.open(graphs[0], threads=1).workers == 1
        assert NerdfModel.open(graphs[0], threads=2, parallel="ops").workers == 1
        # a frame model's bands recompute their halo: onnxruntime's own threads instead
        assert NerdfModel.open(graphs[1], threads=2).workers == 1
        assert NerdfModel.open(graphs[1], threads=2, parallel="chunks").workers == 2

    def test_unknown_parallel_refused(self, graphs):
        with pytest.raises(ValueError, match="parallel"):
            NerdfModel.open(graphs[0], parallel="bands")


class TestFpsCompare:
    def test_models_timed_side_by_side(self, graphs, capsys):
        import json

        from nerdf.bench.fps_compare import main
        code = main([str(graphs[0]), f"{graphs[0]}:ops", f"{graphs[1]}:chunks", "--frame-size",
                     "32x24", "--repeats", "1", "--threads", "2"])
        assert code == 0
        lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
        rows = {r["model"]: r for r in lines if "model" in r}
        assert [r["workers"] for r in rows.values()] == [2, 1, 2]
        assert all(r["fps"] > 0 and r["frame"] == "32x24" for r in rows.values())
        assert lines[-1]["machine"]["cpu_model"]

    def test_bad_parallel_suffix_refused(self, graphs, capsys):
        from nerdf.bench.fps_compare import main
        assert main([f"{graphs[0]}:fast"]) == 2
        assert "fast" in capsys.readouterr().err
