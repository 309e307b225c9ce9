"""nerdf-export: one ONNX graph per student / NeLF / NeRF teacher, parity with PyTorch, int8,
metadata round trip through runtime.model.NerdfModel, provider checks, CLI exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from helpers.scene_infos import Y_UP, H, W, bounded_scene, ndc_scene
from helpers.students import TINY, make_student, write_checkpoint
from nerdf.export import onnx_export as ox
from nerdf.export.cli import main as export_main
from nerdf.export.errors import ExportError
from nerdf.export.parity import PARITY_TOL
from nerdf.export.rays import PARITY_RAYS, parity_rays
from nerdf.runtime import contract
from nerdf.runtime.cameras import Camera, camera_rays, look_at
from nerdf.runtime.model import ModelError, NerdfModel, ProviderError, resolve_provider
from nerdf.train.distill import HeldOut


def torch_render(student, o, d) -> dict:
    with torch.inference_mode():
        out = student(torch.from_numpy(np.asarray(o, np.float32)),
                      torch.from_numpy(np.asarray(d, np.float32)))
    return {k: out[k].numpy() for k in contract.OUTPUTS}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(student, model path, report) for a tiny NDC fourier student."""
    folder = tmp_path_factory.mktemp("export")
    student = make_student(ndc_scene())
    report = ox.export_student(student, folder / "scene.onnx", bench=False)
    return student, folder / "scene.onnx", report


# --------------------------------------------------------------------------- the tests, a class per behaviour


class TestGraph:
    """The exported graph: contract, parity, metadata, int8, graph passes."""

    def test_fp32_parity_checker_and_metadata(self, exported):
        student, path, report = exported
        assert report["parity"]["random"]["rgb_max_abs"] <= PARITY_TOL
        assert report["parity"]["random"]["rays"] == PARITY_RAYS
        model = onnx.load(str(path))
        onnx.checker.check_model(model, full_check=True)
        assert [i.name for i in model.graph.input] == list(contract.INPUTS)
        assert [o.name for o in model.graph.output] == list(contract.OUTPUTS)
        # N is dynamic on every input and output.
        for value in (*model.graph.input, *model.graph.output):
            assert value.type.tensor_type.shape.dim[0].dim_param == "N"
        props = {p.key: p.value for p in model.metadata_props}
        meta = contract.decode_metadata(props, str(path))
        assert meta["head"] == "fourier" and meta["precision"] == "fp32" and meta["opset"] == 17
        assert meta["params"] == student.n_params()
        assert meta["flops_per_ray"] == student.flops_per_ray()
        assert meta["parity_max_abs"] == pytest.approx(report["parity_max_abs"])
        assert meta["model"]["width"] == 32 and meta["scene"] == student.scene
        assert "TorchScript" in meta["exporter"]
        # The scalar Softplus kernel is rewritten into vectorised ops (exact; parity covers it).
        assert meta["graph_passes"] == ["softplus_as_exp_log"] and "Softplus" not in report["ops"]
        # No absolute paths (nor the folder the file was written to) in the metadata.
        blob = json.dumps(props)
        assert str(path.parent) not in blob and "/home/" not in blob and "/root" not in blob
        assert not report["audit"]["float64"]

    def test_metadata_round_trip_through_nerdf_model(self, exported):
        student, path, _ = exported
        model = NerdfModel.open(path)
        assert model.head == "fourier"
        assert model.scene == student.scene
        assert model.providers[0] == "CPUExecutionProvider"
        cam = model.default_camera
        assert (cam.width, cam.height, cam.fx) == (W, H, 30.0)
        info = model.metadata_json()
        json.dumps(info)  # plain JSON
        assert info["scene"]["kind"] == "ndc"

    @pytest.mark.parametrize("n", [1, 7, 5000])
    def test_dynamic_ray_count(self, exported, n):
        student, path, _ = exported
        o, d = parity_rays(student.scene, n, seed=n)
        got = NerdfModel.open(path).render_rays(o, d, chunk=4096)
        ref = torch_render(student, o, d)
        assert got["rgb"].shape == (n, 3) and got["depth"].shape == (n,) and got["opacity"].shape == (n,)
        assert all(v.dtype == np.float32 for v in got.values())
        np.testing.assert_allclose(got["rgb"], ref["rgb"], atol=1e-4, rtol=0)
        np.testing.assert_allclose(got["opacity"], ref["opacity"], atol=1e-4, rtol=0)
        np.testing.assert_allclose(got["depth"], ref["depth"], rtol=1e-4, atol=1e-4)

    def test_camera_render_matches_torch_and_chunking(self, exported):
        student, path, _ = exported
        model = NerdfModel.open(path, threads=1)
        cam = model.default_camera
        ref = torch_render(student, *camera_rays(cam))
        for chunk in (100, 7 * W + 3, 1 << 16):  # chunks that split rows, and one that covers all
            out = model.render_camera(cam, chunk=chunk)
            assert out["rgb"].shape == (H, W, 3) and out["depth"].shape == (H, W)
            np.testing.assert_allclose(out["rgb"].reshape(-1, 3), ref["rgb"], atol=1e-4, rtol=0)
            np.testing.assert_allclose(out["opacity"].ravel(), ref["opacity"], atol=1e-4, rtol=0)
        assert out["rgb"].std() > 1e-3  # the test model is not flat

    def test_empty_ray_batch_and_bad_shapes(self, exported):
        _, path, _ = exported
        model = NerdfModel.open(path)
        out = model.render_rays(np.zeros((0, 3)), np.zeros((0, 3)))
        assert out["rgb"].shape == (0, 3)
        with pytest.raises(ValueError, match="rays_o and rays_d"):
            model.render_rays(np.zeros((4, 2)), np.zeros((4, 2)))
        with pytest.raises(ValueError, match="chunk"):
            model.render_rays(np.zeros((4, 3)), np.zeros((4, 3)), chunk=0)

    def test_nelf_head_bounded_scene_exports(self, tmp_path):
        student = make_student(bounded_scene(), head="rgb", seed=3)
        cams = [Camera.from_fov(look_at([0.0, 1.0, 4.0], np.zeros(3), up=Y_UP), 45.0, 16, 12)]
        report = ox.export_student(student, tmp_path / "nelf.onnx", held_out_rays=cams, bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL and "held_out" in report["parity"]
        model = NerdfModel.open(tmp_path / "nelf.onnx")
        assert model.head == "rgb" and model.scene.kind == "bounded"
        o, d = parity_rays(student.scene, 300)
        np.testing.assert_allclose(model.render_rays(o, d)["rgb"], torch_render(student, o, d)["rgb"],
                                   atol=1e-4, rtol=0)

    def test_held_out_rays_pair_and_bench_report(self, tmp_path):
        student = make_student(bounded_scene(), seed=4)
        o, d = parity_rays(student.scene, 500, seed=9)
        report = ox.export_student(student, tmp_path / "b.onnx", held_out_rays=(o, d))
        assert report["parity"]["held_out"]["rays"] == 500
        fps = report["fps"]
        assert fps["fps_ort_fp32"] > 0 and fps["fps_torch_eager"] > 0 and fps["frame"] == "128x96"
        assert report["ops"]["Sin"] >= 1 and report["ops_optimized"]

    def test_int8_export_with_bounded_error(self, tmp_path):
        student = make_student(ndc_scene(), seed=1)
        cam = Camera(**{"c2w": np.eye(4), "fx": 30.0, "fy": 30.0, "cx": W / 2, "cy": H / 2,
                        "width": W, "height": H})
        image = np.random.default_rng(0).random((1, H, W, 3)).astype(np.float32)
        out = tmp_path / "scene.onnx"
        report = ox.export_student(student, out, int8=True, held_out_rays=HeldOut([cam], image),
                                   bench=False)
        q = report["int8"]
        assert Path(q["path"]) == tmp_path / "scene.int8.onnx" and Path(q["path"]).is_file()
        assert 0 < q["rgb_max_abs"] < 0.05 and q["rgb_mean_abs"] < 0.01
        assert q["psnr_loss_db"] is not None and abs(q["psnr_loss_db"]) < 1.0
        assert q["ops"].get("MatMulInteger", 0) == TINY["depth"] + 1  # MLP layers only
        assert q["ops"].get("MatMul", 0) == 1                          # Fourier decode stays float
        int8 = NerdfModel.open(q["path"])
        assert int8.metadata["precision"] == "int8"
        assert int8.metadata["quantization"]["ops"] == ["MatMul"]
        o, d = parity_rays(student.scene, 256)
        diff = np.abs(int8.render_rays(o, d)["rgb"] - NerdfModel.open(out).render_rays(o, d)["rgb"])
        assert diff.max() < 0.05
        assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.int8.onnx", "scene.onnx"]
        assert {p.stat().st_mode & 0o777 for p in tmp_path.iterdir()} == {0o644}  # not mkstemp's 0600

    def test_failed_parity_leaves_no_file(self, tmp_path):
        student = make_student(ndc_scene())
        with pytest.raises(ExportError, match="parity"):
            ox.export_student(student, tmp_path / "x.onnx", int8=True, bench=False, tolerance=0.0)
        assert list(tmp_path.iterdir()) == []

    def test_nerf_teacher_exports_with_head_nerf(self, tmp_path):
        nerf_teacher = pytest.importorskip("nerdf.train.nerf_teacher")
        scene = bounded_scene()
        cfg = dict(depth=2, width=32, skip=1, pe_xyz=4, pe_dir=2, n_coarse=16, n_fine=8)
        teacher = nerf_teacher.NerfTeacher(cfg, scene, seed=0).eval()
        report = ox.export_teacher(teacher, tmp_path / "nerf.onnx", bench=False)
        assert report["parity_max_abs"] <= PARITY_TOL
        model = NerdfModel.open(tmp_path / "nerf.onnx")
        assert model.head == "nerf" and model.metadata["model"]["type"] == "nerf"


class TestModelFileErrors:
    """Broken, foreign or tampered model files: ModelError naming the file."""

    def test_provider_selection_is_checked(self, exported):
        _, path, _ = exported
        with pytest.raises(ProviderError, match="unknown provider"):
            NerdfModel.open(path, provider="bogus")
        import onnxruntime as ort
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            # Never a silent fallback: asking for the GPU on a CPU-only build is an error.
            with pytest.raises(ProviderError, match="cuda"):
                NerdfModel.open(path, provider="cuda")
        if "TensorrtExecutionProvider" not in ort.get_available_providers():
            with pytest.raises(ProviderError, match="tensorrt"):
                NerdfModel.open(path, provider="tensorrt")
        assert resolve_provider("auto") in ("cuda", "openvino", "cpu")
        assert NerdfModel.open(path, provider="auto").providers

    def test_not_onnx_not_ours_wrong_version(self, exported, tmp_path):
        _, path, _ = exported
        junk = tmp_path / "junk.onnx"
        junk.write_bytes(b"this is not a protobuf \x00\x01")
        with pytest.raises(ModelError, match="junk.onnx"):
            NerdfModel.open(junk)
        with pytest.raises(ModelError, match="not found"):
            NerdfModel.open(tmp_path / "missing.onnx")

        model = onnx.load(str(path))
        foreign = tmp_path / "foreign.onnx"
        del model.metadata_props[:]
        onnx.save(model, str(foreign))
        with pytest.raises(ModelError, match=r"foreign\.onnx.*nerdf_format_version"):
            NerdfModel.open(foreign)

        model = onnx.load(str(path))
        for p in model.metadata_props:
            if p.key == "nerdf_format_version":
                p.value = "99"
        future = tmp_path / "future.onnx"
        onnx.save(model, str(future))
        with pytest.raises(ModelError, match=r"future\.onnx.*version 99"):
            NerdfModel.open(future)


class TestExportCli:
    """nerdf-export on real checkpoints: outputs, reports, bad input."""

    def test_cli_exports_and_prints_json(self, tmp_path, capsys):
        ckpt = write_checkpoint(tmp_path / "run.pt", make_student(ndc_scene()))
        assert export_main([str(ckpt), "--no-bench", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert Path(report["path"]) == tmp_path / "run.onnx" and (tmp_path / "run.onnx").is_file()
        assert report["parity_max_abs"] <= PARITY_TOL and report["size_mb"] > 0
        assert NerdfModel.open(tmp_path / "run.onnx").head == "fourier"

    def test_cli_int8_text_report(self, tmp_path, capsys):
        ckpt = write_checkpoint(tmp_path / "run.pt", make_student(ndc_scene(), head="rgb"))
        out = tmp_path / "m.onnx"
        assert export_main([str(ckpt), "-o", str(out), "--int8", "--no-bench"]) == 0
        text = capsys.readouterr().out
        assert "parity" in text and "int8" in text and "MFLOP/ray" in text
        assert (tmp_path / "m.int8.onnx").is_file()

    @pytest.mark.parametrize("case", ["missing", "corrupt", "version", "kind", "weights"])
    def test_cli_bad_checkpoint_exits_2(self, tmp_path, capsys, case):
        student = make_student(ndc_scene())
        ckpt = tmp_path / "bad.pt"
        if case == "corrupt":
            ckpt.write_bytes(b"PK\x03\x04 truncated")
        elif case == "version":
            write_checkpoint(ckpt, student)
            data = torch.load(ckpt, weights_only=True)
            data["nerdf_checkpoint"] = 99
            torch.save(data, ckpt)
        elif case == "kind":
            write_checkpoint(ckpt, student, kind="optimizer")
        elif case == "weights":
            write_checkpoint(ckpt, student, state_dict={"mlp.inp.weight": torch.zeros(3, 3)})
        code = export_main([str(ckpt), "-o", str(tmp_path / "out.onnx"), "--no-bench"])
        err = capsys.readouterr().err
        assert code == 2
        assert "bad.pt" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "out.onnx").exists()
        assert [p.name for p in tmp_path.iterdir()] == ([] if case == "missing" else ["bad.pt"])

    def test_cli_bad_output_and_arguments(self, tmp_path, capsys):
        ckpt = write_checkpoint(tmp_path / "run.pt", make_student(ndc_scene()))
        assert export_main([str(ckpt), "-o", str(tmp_path / "no" / "such" / "m.onnx")]) == 2
        assert "does not exist" in capsys.readouterr().err
        assert export_main([str(ckpt), "-o", str(tmp_path / "m.txt")]) == 2
        assert export_main([str(ckpt), "--opset", "5"]) == 2
        assert export_main([]) == 2

    @pytest.mark.filterwarnings("ignore:.*no depth map")
    def test_cli_held_out_data_from_a_builtin_layout(self, tmp_path, capsys):
        """--data with a real dataset folder: the scene must match the checkpoint's."""
        scenes = pytest.importorskip("nerdf.train.scenes")
        from nerdf.train.datasets import load_dataset

        folder = tmp_path / "scene"
        scenes.make_scene(folder, rig="orbit", n_views=4, width=16, height=12)
        dataset = load_dataset(folder)
        student = make_student(dataset.scene, seed=5)
        ckpt = write_checkpoint(tmp_path / "run.pt", student)
        assert export_main([str(ckpt), "--data", str(folder), "--int8", "--no-bench", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert "held_out" in report["parity"] and report["int8"]["psnr_loss_db"] is not None

        other = write_checkpoint(tmp_path / "other.pt", make_student(ndc_scene()))
        assert export_main([str(other), "--data", str(folder), "--no-bench"]) == 2
        assert "is not the checkpoint's" in capsys.readouterr().err

    @pytest.mark.slow
    def test_dynamo_exporter_meets_the_same_parity_and_contract(self, tmp_path):
        """--exporter dynamo: the exporter torch maintains gives a graph with the same contract
        (inputs, outputs, dynamic N, metadata) within the same parity bound; the runtime renders it
        like the TorchScript one."""
        from nerdf.runtime.model import NerdfModel

        student = make_student(ndc_scene())
        report = ox.export_student(student, tmp_path / "d.onnx", bench=False, exporter="dynamo")
        assert "dynamo" in report["exporter"] and report["parity_max_abs"] <= PARITY_TOL
        ox.export_student(student, tmp_path / "t.onnx", bench=False)
        a, b = NerdfModel.open(tmp_path / "d.onnx", threads=1), NerdfModel.open(tmp_path / "t.onnx", threads=1)
        cam = a.default_camera.resized(16, 12)
        np.testing.assert_allclose(a.render_camera(cam)["rgb"], b.render_camera(cam)["rgb"], atol=1e-5)
        with pytest.raises(ExportError, match="exporter must be one of"):
            ox.export_student(student, tmp_path / "x.onnx", bench=False, exporter="jit")
