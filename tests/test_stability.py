"""nerdf-bench --suite stability: the quick suite end to end (structure and finiteness, not
figures), and its pieces: exact ground truth at any camera, extrapolated cameras, the pose-risk
calibration and the seed aggregation."""

import argparse
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from helpers.builtin_scenes import TINY
from nerdf.bench import stability, stability_cases, stability_summary, stability_views
from nerdf.runtime.pose_stats import look_at_centre, pose_risk


def _args(**kw):
    base = dict(quick=True, seeds=None, scene_views=None, sparse=None, factors=None,
                teacher_steps=None, steps=None, batch=None, data=None, real=None, factor=None,
                scene=None)
    base.update(kw)
    return argparse.Namespace(**base)


# --------------------------------------------------------------------------- smoke (end to end)


class TestSmoke:
    """The quick suite writes its JSON, report and charts; --resume keeps every run."""

    @pytest.mark.slow
    def test_quick_suite_writes_report_json_and_charts(self, tmp_path):
        out = tmp_path / "stab"
        cmd = [sys.executable, "-m", "nerdf.bench.cli", "--suite", "stability", "--quick",
               "--cache", str(tmp_path / "scenes"), "-o", str(out), "--threads", "1"]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        assert "[1/6] forward seed 0" in result.stderr          # progress per case and seed

        data = json.loads((out / "stability.json").read_text())
        assert set(data["summary"]) == {"forward", "sparse-5", "orbit"}
        assert data["summary"]["sparse-5"]["n_train"] == 5
        for case, s in data["summary"].items():
            assert s["seeds"] == 2
            assert set(s["methods"]) == set(stability_cases.METHOD_ORDER) - (
                set() if case != "sparse-5" else {"NeRDF (exact teacher)", "NeLF (exact teacher)"}), case
            for m, e in s["methods"].items():
                assert e["psnr"]["n"] == 2 and math.isfinite(e["psnr"]["mean"]), (case, m)
                assert e["psnr"]["std"] >= 0
                assert e["non_finite_views"] == 0, (case, m)
        fwd = data["summary"]["forward"]["methods"]
        for m, e in fwd.items():
            # every region of the analytic scene is visible in the tiny held-out views
            assert set(e["regions"]) == set(stability_cases.REGIONS), m
            assert [c["factor"] for c in e["extrapolation"]] == [0.0, 1.0, 2.0]
            risks = [c["pose_risk"]["mean"] for c in e["extrapolation"]]
            assert risks[0] < 0.05 and risks[0] < risks[1] < risks[2], (m, risks)
            assert e["extrapolation"][0]["drop_db"]["mean"] == 0.0
        assert set(data["calibration"]) == set(fwd)
        ts = data["training_stability"]
        exact = {"NeRDF (exact teacher)", "NeLF (exact teacher)"}
        assert set(ts) == {"teacher", "NeRDF", "NeLF"} | exact
        # the pipeline models train in every case and seed, the exact-teacher students in forward
        # and orbit; every one of them finished with a finite loss
        assert all(t["runs"] == (4 if k in exact else 6) == t["finite"] for k, t in ts.items()), ts
        assert data["non_finite_views"] == 0
        assert len(data["failures"]) == len(stability_cases.METHOD_ORDER)

        md = (out / "stability.md").read_text()
        for heading in ("## Where each method fails", "## Cases", "## Regions", "## View extrapolation",
                        "## Precision", "## Training stability"):
            assert heading in md, heading
        for chart in ("extrapolation.png", "sparse.png", "regions.png"):
            assert (out / chart).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", chart
        assert not list(out.glob("*.tmp*"))
        # the journal holds one line per finished run; --resume keeps them all (same result)
        assert len((out / "runs.jsonl").read_text().splitlines()) == 6
        again = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
        assert again.returncode == 0, again.stderr[-2000:]
        assert again.stderr.count("kept from") == 6
        assert json.loads((out / "stability.json").read_text())["summary"] == data["summary"]
        # without --resume every run is scored again, on the models already trained (train.json)
        rescored = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert rescored.returncode == 0, rescored.stderr[-2000:]
        assert rescored.stderr.count("reusing the models") == 6
        assert rescored.stderr.count("reusing the exact-teacher students") == 4
        assert json.loads((out / "stability.json").read_text())["summary"] == data["summary"]


# --------------------------------------------------------------------------- exceptions


@pytest.mark.slow  # a subprocess per bad option: 4 s each
class TestExceptions:
    """Bad options are one-line errors; --resume refuses another settings' journal."""

    @pytest.mark.parametrize("argv, needle", [
        (["--seeds", "0"], "--seeds"),
        (["--sparse", "1"], "--sparse"),
        (["--factors", "1,x"], "--factors"),
        (["--real", "/nonexistent/capture"], "/nonexistent/capture"),
        (["--scene", "builtin:forward"], "--scene"),
    ])
    def test_bad_options_are_one_line_errors(self, tmp_path, argv, needle):
        cmd = [sys.executable, "-m", "nerdf.bench.cli", "--suite", "stability", "--quick",
               "-o", str(tmp_path / "o"), *argv]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert result.returncode == 2
        assert needle in result.stderr and "Traceback" not in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1

    def test_resume_refuses_a_journal_of_other_settings(self, tmp_path):
        journal = tmp_path / "runs.jsonl"
        journal.write_text(json.dumps({"settings": {"seeds": 9}, "run": {"case": "forward",
                                                                         "seed": 0}}) + "\n")
        with pytest.raises(stability_cases.StabilityError, match="other settings"):
            stability._read_journal(journal, stability_cases.stability_settings(_args()))
        # a line cut short by a kill is skipped, not an error
        journal.write_text('{"settings": {"see')
        assert stability._read_journal(journal, stability_cases.stability_settings(_args())) == {}


# --------------------------------------------------------------------------- ground truth


class TestExactGroundTruth:
    """Views rendered exactly at dataset cameras reproduce the dataset's images."""

    def test_exact_views_reproduce_the_dataset_images(self, tiny_forward):
        """Round trip: the analytic field rendered at a dataset camera of the loaded frame is that
        view's image (to 8-bit quantisation), so extrapolated cameras get true ground truth."""
        dataset, analytic = tiny_forward
        cams, images = dataset.subset("test")
        views = stability_views.exact_views(analytic, cams[:2], n_samples=TINY["n_samples"])
        for v, img in zip(views, images[:2]):
            assert v["rgb"].shape == img.shape
            assert np.abs(v["rgb"] - img).max() <= 1.0 / 255 + 1e-4
            assert set(v["masks"]) == set(stability_cases.REGIONS)
            assert all(m.dtype == bool and m.shape == img.shape[:2] for m in v["masks"].values())


class TestExtrapolatedCameras:
    """Extrapolated cameras move linearly with the factor, aim at the centre, raise risk."""

    def test_extrapolated_cameras_scale_with_the_spread_and_raise_the_risk(self, tiny_forward):
        dataset, _ = tiny_forward
        from nerdf.train.scene_spec import attach_pose_distribution

        dataset = attach_pose_distribution(dataset)
        train, _ = dataset.subset("train")
        cams = stability_views.extrapolation_cameras(train, [0.0, 1.0, 2.0], train[0], n_directions=4)
        assert [c["factor"] for c in cams] == [0.0] + [1.0] * 4 + [2.0] * 4
        centre = cams[0]["camera"].c2w[:3, 3]
        np.testing.assert_allclose(centre, np.mean([c.c2w[:3, 3] for c in train], 0), atol=1e-9)
        target = look_at_centre(np.stack([c.c2w for c in train]))
        for one, two in zip(cams[1:5], cams[5:]):
            off1 = one["camera"].c2w[:3, 3] - centre
            off2 = two["camera"].c2w[:3, 3] - centre
            np.testing.assert_allclose(off2, 2.0 * off1, atol=1e-9)       # linear in the factor
            for c in (one, two):                 # still aimed at the point the capture looks at
                c2w = c["camera"].c2w
                to_target = (target - c2w[:3, 3]) / np.linalg.norm(target - c2w[:3, 3])
                np.testing.assert_allclose(-c2w[:3, 2], to_target, atol=1e-9)
        dist = dataset.scene.pose_distribution
        risk = {f: np.mean([pose_risk(dist, c["camera"].c2w) for c in cams if c["factor"] == f])
                for f in (0.0, 1.0, 2.0)}
        assert risk[0.0] < 0.1 < risk[1.0] < risk[2.0]
        assert 1.6 < risk[2.0] / risk[1.0] < 2.4            # about linear in the distance


# --------------------------------------------------------------------------- calibration


def _curve(points):
    return [{"factor": f, "pose_risk": {"mean": r, "std": 0.0, "n": 1},
             "drop_db": {"mean": d, "std": 0.0, "n": 1}} for f, r, d in points]


class TestRiskAtDrop:
    """The pose risk at the 3 dB drop is interpolated, or reported as never reached."""

    def test_risk_at_drop_interpolates_between_factors(self):
        c = stability_summary.risk_at_drop(_curve([(0, 0.0, 0.0), (1, 1.0, 1.0), (2, 2.0, 5.0)]))
        assert c["pose_risk"] == pytest.approx(1.5) and c["factor"] == pytest.approx(1.5)

    def test_risk_at_drop_says_when_never_reached(self):
        c = stability_summary.risk_at_drop(_curve([(0, 0.0, 0.0), (1, 1.0, 0.5), (2, 2.0, 1.0)]))
        assert c["pose_risk"] is None and c["max_drop_db"] == 1.0 and c["at_risk"] == 2.0


class TestSeedAggregation:
    """Seeds aggregate to mean and std; non-finite renders are counted, not scored."""

    def test_summary_is_mean_and_std_over_seeds(self):
        def run(seed, value):
            row = {"finite": True, "psnr": value, "ssim": 0.5, "regions": {"thin": value - 4}}
            return {"case": "forward", "seed": seed, "n_train": 8, "training": {},
                    "eval": {"NeRDF": {"test": [row, dict(row)]}}}
        s = stability_summary.summarise([run(0, 20.0), run(1, 22.0)], [0.0])
        e = s["forward"]["methods"]["NeRDF"]
        assert e["psnr"] == {"mean": 21.0, "std": 1.0, "n": 2}
        assert e["regions"]["thin"]["mean"] == 17.0
        lines = stability_summary.failures(s, {})
        assert "thin regions" in lines[0] and "-4.0 dB" in lines[0]

    def test_non_finite_renders_are_counted_not_scored(self):
        gt = np.zeros((4, 4, 3), np.float32)
        bad = gt.copy()
        bad[0, 0, 0] = np.nan
        assert stability_views.score_view(bad, gt, None) == {"finite": False}
        assert stability_views.score_view(gt + 0.1, gt, None)["psnr"] == pytest.approx(20.0)


class TestFailures:
    """The failure lines name students that fall behind their teacher."""

    def test_failures_name_a_student_that_falls_behind_its_teacher(self):
        def entry(v):
            return {"psnr": {"mean": v, "std": 0.0, "n": 1}, "regions": {}}
        s = {"forward": {"n_train": 8, "methods": {"teacher": entry(20.0), "NeLF": entry(19.8)}},
             "orbit": {"n_train": 8, "methods": {"teacher": entry(18.0), "NeLF": entry(15.0)}}}
        teacher, nelf = stability_summary.failures(s, {})
        assert "nothing measured here loses 3 dB" in teacher
        assert "orbit (15.00 dB, -4.8 dB against forward)" in nelf
        assert "distilling orbit (3.0 dB below its teacher)" in nelf
        assert "distilling forward" not in nelf                  # 0.2 dB is within TEACHER_GAP_DB
