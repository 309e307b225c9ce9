"""nerdf-bench: the --quick run on the tiny built-in scene writes every key, a table and a PNG;
plus the pure pieces (stage classification, right-sizing, equal-FPS comparison)."""

import dataclasses
import json
import math
import struct
import subprocess
import sys

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from helpers.builtin_scenes import TINY
from nerdf.bench import analysis, cli, profiling, report, sweep
from nerdf.bench import methods as bench_methods

TABLE_HEADER = "| method | size | depth | width | K | params | MB | FLOPs/ray | PSNR | SSIM | FPS |"


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG signature"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


class TestQuickBenchOnACapture:
    """nerdf-bench DATA --teacher GRID --quick: the teacher's own tables join the sweep (NeRDF+vm,
    NeLF+vm) and the frontier over every configuration is in bench.json, bench.md and the chart."""

    @pytest.mark.slow  # a quick sweep of six methods: about 60 s
    def test_grid_teacher_adds_the_vm_students_and_the_frontier(self, scene_cache, tiny_forward,
                                                                 tmp_path):
        from helpers.teachers import textured_teacher
        from nerdf.train import builtin
        from nerdf.train.checkpoint import build_checkpoint, save_checkpoint

        dataset, _ = tiny_forward
        teacher = textured_teacher(dataset.scene)
        save_checkpoint(tmp_path / "t.pt", build_checkpoint(
            "teacher", dict(teacher.config), dataset.scene.to_dict(), teacher.state_dict()))
        data = builtin.builtin_dir(scene_cache, "forward", TINY["n_views"], TINY["width"],
                                   TINY["height"], TINY["seed"])
        out = tmp_path / "bench"
        cmd = [sys.executable, "-m", "nerdf.bench.cli", str(data), "--teacher",
               str(tmp_path / "t.pt"), "--quick", "--upsample", "none", "-o", str(out),
               "--threads", "1", "--no-nerf-teacher"]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, result.stderr[-3000:]
        bench = json.loads((out / "bench.json").read_text())
        names = {m["name"] for m in bench["methods"]}
        assert {"NeRDF+vm", "NeLF+vm"} <= names
        vm_rows = [p for p in bench["points"] if p["method"].endswith("+vm")]
        assert len(vm_rows) == 4   # two quick sizes each
        for row in vm_rows:
            assert row["status"] == "ok", row["status"]
            assert row["grid"]["vm"]["res"] and "VM tables" in row["encoding"]
            assert row["parity_max_abs"] <= 1e-4
        # The frontier: measured configurations no other beats in both FPS and PSNR.
        front = bench["frontier"]
        ok = [p for p in bench["points"] if bench_methods.is_ok(p) and "teacher" not in p["method"]]
        assert front and all(any(q["method"] == f["method"] and q["size"] == f["size"] for q in ok)
                             for f in front)
        for f in front:
            assert not any(q["fps"] > f["fps"] and q["psnr"] > f["psnr"] for q in ok), f
        assert [f["fps"] for f in front] == sorted(f["fps"] for f in front)
        assert "## The frontier" in (out / "bench.md").read_text()
        # --no-nerf-teacher: no NeRF teacher point, and the ratio that needs one says why.
        assert not any(p["method"] == "NeRF teacher" for p in bench["points"])
        assert bench["teacher"]["source"] == "none (--no-nerf-teacher)"
        assert "not measured" in bench["ratio_notes"]["nerdf_vs_teacher_speedup"]
        assert (out / "psnr_vs_fps.png").stat().st_size > 10_000

    def test_no_nerf_teacher_needs_a_teacher_to_distil_from(self, scene_cache, tmp_path):
        from nerdf.train import builtin

        data = builtin.builtin_dir(scene_cache, "forward", TINY["n_views"], TINY["width"],
                                   TINY["height"], TINY["seed"])
        result = subprocess.run([sys.executable, "-m", "nerdf.bench.cli", str(data), "--quick",
                                 "--no-nerf-teacher", "-o", str(tmp_path / "b")],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 2 and "Traceback" not in result.stderr
        assert "--no-nerf-teacher" in result.stderr and "--teacher" in result.stderr

    def test_no_vm_without_a_grid_teacher_or_with_no_vm(self):
        from helpers.scene_infos import ndc_scene
        from helpers.teachers import textured_teacher
        from nerdf.train.teacher_features import vm_config_from_teacher

        settings = cli.settings_from_args(cli.build_parser().parse_args(
            ["--scene", "builtin:forward", "--quick", "-o", "x"]))
        tables = vm_config_from_teacher(textured_teacher(ndc_scene()))
        vm = bench_methods.VmSpec(tables)
        names = lambda s, v: [m.name for m in bench_methods.sweep_methods(s, v)]
        assert "NeRDF+vm" not in names(settings, None)
        assert names(settings, vm)[-2:] == ["NeRDF+vm", "NeLF+vm"]
        assert "NeRDF+vm" not in names(dataclasses.replace(settings, vm=False), vm)
        cfg = bench_methods.vm_methods(vm)[0].config(2, 16, 4)
        assert cfg.grid == "vm" and cfg.vm == tables and cfg.grid_lr_scale == 0.0


class TestQuickBench:
    """nerdf-bench --quick writes every key, the markdown table and the plot."""

    @pytest.mark.slow
    def test_quick_bench_writes_json_table_and_plot(self, scene_cache, tmp_path):
        out = tmp_path / "bench"
        cmd = [sys.executable, "-m", "nerdf.bench.cli", "--scene", "builtin:forward", "--quick",
               "--cache", str(scene_cache), "--scene-views", str(TINY["n_views"]),
               "--scene-size", f"{TINY['width']}x{TINY['height']}", "-o", str(out), "--threads", "1"]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        assert "[nerdf-bench" in result.stderr  # progress lines
        assert "generating" not in result.stderr  # the fixture's cached scene was used

        data = json.loads((out / "bench.json").read_text())
        # The machine beside every figure: the CPU and the flags that decide int8 / bf16 speed.
        assert data["machine"]["cpu_model"] and set(data["machine"]["cpu_flags"]) >= {
            "amx", "avx512_vnni", "avx_vnni", "avx512_bf16"}
        points = data["points"]
        for p in points:
            for key in bench_methods.POINT_KEYS:
                assert key in p, (p["method"], key)
        methods = [p["method"] for p in points]
        assert methods.count("NeRDF") == 2 and methods.count("NeLF") == 2
        # The tri-plane students: the same sizes as the paper's encoding, same measurements.
        assert methods.count("NeRDF+planes") == 2 and methods.count("NeLF+planes") == 2
        by_method = lambda m: {p["size"] for p in points if p["method"] == m}
        assert by_method("NeRDF+planes") == by_method("NeRDF")
        assert by_method("NeLF+planes") == by_method("NeLF")
        for p in points:
            if p["method"].endswith("+planes"):
                assert p["grid"]["n_points"] == 8 and "planes" in p["encoding"], p
                assert p["baseline"] == p["method"].split("+")[0]
        assert {m["name"] for m in data["methods"]} == {"NeRDF", "NeLF", "NeRDF+planes",
                                                          "NeLF+planes"}
        teacher = {p["size"]: p for p in points if p["method"] == "NeRF teacher"}
        assert set(teacher) == {"64", "64+128"}
        assert teacher["64+128"]["flops_per_ray"] > teacher["64"]["flops_per_ray"]
        grid = [p for p in points if p["method"] == "grid teacher"]
        assert len(grid) == 1 and grid[0]["status"]  # measured, or says why not
        for p in points:
            if p["method"] in ("NeRDF", "NeLF", "NeRDF+planes", "NeLF+planes", "NeRF teacher"):
                assert p["status"] == "ok", p["status"]
                for key in ("psnr", "ssim", "fps", "mb", "params", "flops_per_ray"):
                    assert isinstance(p[key], (int, float)) and math.isfinite(p[key]), (p["size"], key)

        # Frame models of the right-sized NeRDF (quick: x2), fp32 and int8, and every student
        # timed again in one interleaved measurement; edge_fps names one of the points.
        frames = [p for p in points if p["method"].startswith("NeRDF x2")]
        assert sorted(p["method"] for p in frames) == ["NeRDF x2", "NeRDF x2 int8"]
        assert all(p["status"] == "ok" and p["upsample"] == 2 and p["fps"] > 0 for p in frames)
        assert frames[0]["size"] == data["right_sized"]["size"] + " x2"
        students = [p for p in points if p["status"] == "ok" and "teacher" not in p["method"]
                    and "OpenVINO" not in p["method"]]
        assert len({p["timing"]["interleaved_with"] for p in students}) == 1
        assert data["ratios"]["edge_fps"] in [p["fps"] for p in students]
        assert data["ratios"]["edge_psnr_loss_db"] <= 1.0

        assert set(data["ratios"]) == set(bench_methods.RATIO_KEYS)
        for key in bench_methods.RATIO_KEYS:
            value, note = data["ratios"][key], data["ratio_notes"][key]
            assert note, key
            assert value is None or (isinstance(value, (int, float)) and math.isfinite(value)), key
            assert key in result.stdout  # printed at the end
        shares = data["stages"]["stages"]
        assert set(shares) >= {"encoding", "mlp", "rendering"}
        assert abs(sum(v["share"] for v in shares.values()) - 1.0) < 1e-6
        # Planes against the paper's encoding at equal size: both heads, every size.
        for key in ("planes_minus_paper_db_at_equal_size", "planes_vs_paper_fps_at_equal_size"):
            assert isinstance(data["ratios"][key], float) and math.isfinite(data["ratios"][key]), key
            assert "NeRDF+planes" in data["ratio_notes"][key]
        pairs = data["planes_vs_paper"]
        assert {(c["method"], c["baseline"]) for c in pairs} == {("NeRDF+planes", "NeRDF"),
                                                                ("NeLF+planes", "NeLF")}
        assert len(pairs) == 4
        for c in pairs:
            assert math.isfinite(c["psnr_gain_db"]) and c["fps_ratio"] > 0 and c["params_ratio"] > 0
        assert data["ratios"]["planes_minus_paper_db_at_equal_size"] == pytest.approx(
            next(c["psnr_gain_db"] for c in pairs if c["method"] == "NeRDF+planes"
                 and c["size"] == data["reference_point"]["size"]))
        assert data["stages"]["ceiling"]["ceiling_gflops"] > 0
        assert data["stages"]["torch_eager_seconds"] > 0
        assert data["precision"]["int8"]["fps"] > 0
        assert data["precision"]["openvino"]  # measured or "not installed"
        right = data["right_sized"]
        assert right["method"] == "NeRDF"

        md = (out / "bench.md").read_text()
        assert TABLE_HEADER in md
        assert "right-sized" in md and "## Ratios" in md
        assert "| NeRDF+planes | D2-W16-K4 |" in md and "| NeLF+planes | D2-W32 |" in md
        assert "### Planes against the paper's encoding at equal size" in md
        assert "| NeRDF+planes | NeRDF | D2-W16-K4 |" in md

        png = (out / "psnr_vs_fps.png").read_bytes()
        w, h = _png_size(png)
        assert w >= 400 and h >= 300 and len(png) > 10_000


class TestSweepMethods:
    """The sweep runs the planes students by default; --no-planes drops them."""

    def test_no_planes_and_ablations_keep_the_paper_encoding(self):
        args = cli.build_parser().parse_args(["--scene", "builtin:forward", "-o", "x", "--quick"])
        names = [m.name for m in bench_methods.sweep_methods(cli.settings_from_args(args))]
        assert names == ["NeRDF", "NeLF", "NeRDF+planes", "NeLF+planes"]
        configs = bench_methods.sweep_configs(dataclasses.replace(cli.settings_from_args(args), ks=[4, 8]))
        planes = [cfg for m, cfg in configs if m.name == "NeRDF+planes"]
        assert [c.n_fourier for c in planes] == [4, 8, 4, 8] and all(c.grid == "planes" for c in planes)
        assert all(cfg.grid == "none" for m, cfg in configs if m.grid is None)
        args = cli.build_parser().parse_args(["--scene", "builtin:forward", "-o", "x", "--no-planes"])
        assert [m.name for m in bench_methods.sweep_methods(cli.settings_from_args(args))] == ["NeRDF", "NeLF"]
        full = bench_methods.sweep_methods(cli.settings_from_args(
            cli.build_parser().parse_args(["--scene", "builtin:forward", "-o", "x"])))
        assert full[2].grid == bench_methods.GRID_FULL and full[2].config(4, 256, 12).n_points == 8


class TestPlot:
    """The plot gives each method its own style, and no two labels overlap."""

    def test_plot_labels_do_not_overlap(self, tmp_path):
        """A crowded chart: every method its own style, no two labels overlapping."""
        from matplotlib.transforms import Bbox

        rng = np.random.default_rng(0)
        pts = []
        for method, base in (("NeRDF", 27.0), ("NeLF", 26.0), ("NeRDF+planes", 27.5), ("NeLF+planes", 26.5)):
            for d in (4, 8):
                for w in (128, 256, 384):
                    pts.append(_pt(method, d, w, None, base + d / 8 + w / 384 + rng.normal(0, 0.1),
                                   30.0 * 128 / w * 4 / d * rng.uniform(0.9, 1.1), d * w * w))
        result = {"points": pts, "settings": {"size": [64, 48], "threads": 1}, "scene": "crowded",
                  "methods": [{"name": n} for n in ("NeRDF", "NeLF", "NeRDF+planes", "NeLF+planes")],
                  "right_sized": analysis.right_sized(pts)}
        placed = report.write_plot(tmp_path / "p.png", result)
        assert len(placed) >= 8
        boxes = [Bbox.from_extents(*b) for _, b in placed]
        assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
        styles = report.plot_styles([p["method"] for p in pts] + ["NeRF teacher", "something new"])
        assert len(set(styles.values())) == len(styles)
        assert (tmp_path / "p.png").stat().st_size > 10_000


class TestPlanesVsPaper:
    """Planes students are compared with paper students of the same size only."""

    def test_planes_vs_paper_pairs_equal_sizes(self):
        pts = [_pt("NeRDF", 4, 128, 8, 27.0, 20.0, 100), _pt("NeRDF", 8, 384, 12, 28.0, 4.0, 900),
               _pt("NeRDF+planes", 4, 128, 8, 30.0, 10.0, 150),
               _pt("NeRDF+planes", 8, 384, 12, 32.5, 2.0, 1000),
               _pt("NeLF+planes", 4, 128, None, 29.0, 11.0, 140)]  # no NeLF twin: left out
        for p in pts:
            p["params"], p["mb"] = 10, 1.0
            if "+" in p["method"]:
                p["baseline"], p["params"], p["mb"] = p["method"].split("+")[0], 30, 2.0
        pairs = analysis.planes_vs_paper(pts)
        assert [(c["method"], c["size"]) for c in pairs] == [("NeRDF+planes", "D4-W128-K8"),
                                                              ("NeRDF+planes", "D8-W384-K12")]
        assert pairs[0]["psnr_gain_db"] == pytest.approx(3.0) and pairs[0]["fps_ratio"] == pytest.approx(0.5)
        assert pairs[0]["params_ratio"] == pytest.approx(3.0) and pairs[0]["mb_ratio"] == pytest.approx(2.0)
        ratios, notes = analysis.compute_ratios(pts, {}, {}, None)
        assert ratios["planes_minus_paper_db_at_equal_size"] == pytest.approx(4.5)  # the paper's size
        assert ratios["planes_vs_paper_fps_at_equal_size"] == pytest.approx(0.5)
        assert "D8-W384-K12" in notes["planes_vs_paper_fps_at_equal_size"]


class TestBadArguments:
    """Bad arguments exit 2 with a message naming the flag."""

    def test_bad_arguments_exit_2(self, tmp_path, capsys):
        assert cli.main(["-o", str(tmp_path / "x")]) == 2  # neither DATA nor --scene
        assert "exactly one" in capsys.readouterr().err
        assert cli.main(["--scene", "builtin:forward", "-o", str(tmp_path / "x"),
                           "--frame-size", "big"]) == 2
        assert "--frame-size" in capsys.readouterr().err
        # --size means only the student's size: elsewhere it names the new spelling
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["--scene", "builtin:forward", "-o", str(tmp_path / "x"), "--size", "9x9"])
        assert exit_info.value.code == 2 and "--size is now --frame-size" in capsys.readouterr().err

    def test_ablations_on_a_dataset_need_a_teacher(self, tmp_path, capsys):
        from nerdf.train.scenes import make_scene

        make_scene(tmp_path / "scene", rig="forward", n_views=4, width=16, height=12, seed=0)
        rc = cli.main([str(tmp_path / "scene"), "--ablations", "--quick", "-o", str(tmp_path / "o")])
        assert rc == 2
        assert "--ablations on a dataset needs --teacher" in capsys.readouterr().err


def _toy_graph() -> onnx.ModelProto:
    """rays -> Sin -> Concat -> MatMul+Add+Relu -> MatMul+Add (residual) -> MatMul -> Reshape
    -> Sigmoid -> ReduceSum: the shape of a student's graph."""
    rng = np.random.default_rng(0)
    init = lambda name, *shape: numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32), name)
    inits = [init("w0", 6, 8), init("b0", 8), init("w1", 8, 8), init("w2", 8, 4),
             numpy_helper.from_array(np.array([-1, 2, 2], np.int64), "shape")]
    n = helper.make_node
    nodes = [n("Sin", ["x"], ["s"], name="enc_sin"),
             n("Concat", ["x", "s"], ["feat"], axis=1, name="enc_cat"),
             n("MatMul", ["feat", "w0"], ["h0"], name="l0"),
             n("Add", ["h0", "b0"], ["h0b"], name="l0_bias"),
             n("Relu", ["h0b"], ["a0"], name="l0_relu"),
             n("MatMul", ["a0", "w1"], ["h1"], name="l1"),
             n("Relu", ["h1"], ["a1"], name="l1_relu"),
             n("Add", ["a0", "a1"], ["r1"], name="residual"),
             n("MatMul", ["r1", "w2"], ["y"], name="out"),
             n("Reshape", ["y", "shape"], ["c"], name="coeffs"),
             n("Sigmoid", ["c"], ["sig"], name="decode"),
             n("ReduceSum", ["sig"], ["rgb"], keepdims=0, name="composite")]
    graph = helper.make_graph(nodes, "toy", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3])],
                              [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, None)], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


class TestStageClassification:
    """Graph nodes split into encoding, MLP and rendering; no MatMul is refused."""

    def test_classify_nodes_splits_encoding_mlp_rendering(self):
        model = _toy_graph()
        stages = profiling.classify_nodes(model)
        assert stages["enc_sin"] == stages["enc_cat"] == "encoding"
        for name in ("l0", "l0_bias", "l0_relu", "l1", "l1_relu", "residual", "out"):
            assert stages[name] == "mlp", name
        for name in ("coeffs", "decode", "composite"):
            assert stages[name] == "rendering", name
        assert profiling.mlp_flops_per_row(model, stages) == 2 * (6 * 8 + 8 * 8 + 8 * 4)

    def test_classify_nodes_needs_a_matmul(self):
        graph = helper.make_graph([helper.make_node("Sin", ["x"], ["y"], name="s")], "nomlp",
                                  [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                                  [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
        with pytest.raises(ValueError, match="MLP"):
            profiling.classify_nodes(helper.make_model(graph))


def _pt(method, d, w, k, psnr, fps, flops):
    return sweep._point(method, bench_methods.size_label(d, w, k), d, w, k, psnr=psnr, fps=fps,
                        flops_per_ray=flops)


class TestRightSizing:
    """The right-sized point is the cheapest NeRDF within half a dB of the best."""

    def test_right_sized_is_cheapest_within_half_a_db(self):
        pts = [_pt("NeRDF", 8, 384, 12, 30.0, 1.0, 3000), _pt("NeRDF", 4, 256, 8, 29.6, 3.0, 900),
               _pt("NeRDF", 4, 128, 8, 29.0, 8.0, 300), _pt("NeLF", 4, 128, None, 31.0, 9.0, 250)]
        assert analysis.right_sized(pts)["size"] == "D4-W256-K8"
        assert analysis.right_sized([p for p in pts if p["method"] == "NeLF"]) is None


class TestEqualFpsComparison:
    """NeRDF minus NeLF is read at equal FPS (log-interpolated), else at equal size."""

    def test_nerdf_minus_nelf_interpolates_in_log_fps_else_equal_size(self):
        nelf = [_pt("NeLF", 4, 128, None, 26.0, 1.0, 1), _pt("NeLF", 4, 256, None, 28.0, 100.0, 1)]
        point = _pt("NeRDF", 4, 256, 8, 30.0, 10.0, 1)  # log10 FPS halfway: NeLF 27 dB there
        diff, how = analysis.nerdf_minus_nelf(point, nelf)
        assert diff == pytest.approx(3.0) and "interpolated" in how
        fast = _pt("NeRDF", 4, 256, 8, 30.0, 1000.0, 1)  # beyond the NeLF curve: equal size
        diff, how = analysis.nerdf_minus_nelf(fast, nelf)
        assert diff == pytest.approx(2.0) and "equal size" in how
        lone = _pt("NeRDF", 2, 32, 4, 30.0, 1000.0, 1)
        assert analysis.nerdf_minus_nelf(lone, nelf)[0] is None


class TestRatios:
    """With nothing measured every ratio is null and says why."""

    def test_ratios_are_null_with_reasons_when_nothing_was_measured(self):
        ratios, notes = analysis.compute_ratios([], {"status": "not exported"},
                                             {"int8": {"status": "no int8"}}, None)
        assert set(ratios) == set(bench_methods.RATIO_KEYS) and all(v is None for v in ratios.values())
        assert all(notes[k] for k in bench_methods.RATIO_KEYS)


class TestQuickAblations:
    """--quick --ablations writes the paper's Tables 5, 6 and 7."""

    @pytest.mark.slow
    def test_quick_ablations_write_the_three_paper_tables(self, scene_cache, tmp_path):
        out = tmp_path / "ablations"
        cmd = [sys.executable, "-m", "nerdf.bench.cli", "--scene", "builtin:forward", "--quick",
               "--ablations", "--cache", str(scene_cache), "--scene-views", str(TINY["n_views"]),
               "--scene-size", f"{TINY['width']}x{TINY['height']}", "-o", str(out), "--threads", "1",
               "--steps", "10"]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        rows = json.loads((out / "bench.json").read_text())["ablations"]["rows"]
        by_table = {t: [r for r in rows if r["table"] == t] for t in ("5", "6", "7")}
        assert [len(v) for v in by_table.values()] == [4, 5, 5]
        assert all(math.isfinite(r["psnr"]) and r["steps"] == 10 for r in rows)
        assert [r["config"]["n_fourier"] for r in by_table["6"]] == [4, 8, 12, 16, 24]
        assert {r["config"]["encoding"] for r in by_table["7"]} == {
            "origin,direction", "points", "direction,points", "origin,points", "origin,direction,points"}
        assert by_table["5"][1]["config"]["head"] == "rgb"
        assert by_table["5"][2]["train"] == {"ovs": False} and by_table["5"][3]["train"] == {"vdc_weight": 0.0}
        # The built-in scene has exact depth: the distribution-head rows report its error.
        assert by_table["5"][0]["depth_abs_rel"] is not None and by_table["5"][1]["depth_abs_rel"] is None
        md = (out / "bench.md").read_text()
        for title in ("Table 5", "Table 6", "Table 7"):
            assert title in md
        assert md.count("| variant | PSNR dB | Δ dB | SSIM | depth abs rel |") == 3


class TestShippingChoice:
    """bench.frontier.pick: what nerdf-pipeline ships among its candidates."""

    POINTS = {"full": {"psnr": 30.0, "fps": 2.0}, "x2": {"psnr": 29.5, "fps": 8.0},
              "x4": {"psnr": 28.0, "fps": 25.0}}

    def test_most_accurate_at_the_target(self):
        from nerdf.bench.frontier import pick
        assert pick(self.POINTS, 5.0)[0] == "x2"
        assert pick(self.POINTS, 1.0)[0] == "full"
        assert pick(self.POINTS, 25.0)[0] == "x4"

    def test_fastest_when_none_reaches_it(self):
        from nerdf.bench.frontier import pick
        name, rule = pick(self.POINTS, 100.0)
        assert name == "x4" and "none reaches" in rule

    def test_choice_is_never_dominated(self):
        from nerdf.bench.frontier import pick
        gen = np.random.default_rng(0)
        for _ in range(50):
            points = {str(i): {"psnr": float(gen.uniform(20, 30)), "fps": float(gen.uniform(1, 30))}
                      for i in range(6)}
            target = float(gen.uniform(0, 35))
            best = points[pick(points, target)[0]]
            if any(p["fps"] >= target for p in points.values()):
                assert not any(p["psnr"] > best["psnr"] and p["fps"] >= best["fps"]
                               for p in points.values())

    def test_never_more_than_max_loss_under_the_full_student(self):
        from nerdf.bench.frontier import pick
        assert pick(self.POINTS, 25.0, max_loss_db=1.0)[0] == "x2"   # x4 is 2 dB under
        name, rule = pick(self.POINTS, 100.0, max_loss_db=0.1)
        assert name == "full" and "within 0.1 dB" in rule

    def test_no_candidates_refused(self):
        from nerdf.bench.frontier import pick
        with pytest.raises(ValueError):
            pick({}, 10.0)
