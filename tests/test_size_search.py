"""--size auto: the search rules on scripted candidates, and one real tiny search end to end."""

import json
import subprocess
import sys

import pytest

from nerdf.train import size_search as ss

LADDER = [ss.Candidate(2, 64, 4, 32), ss.Candidate(4, 128, 8, 48), ss.Candidate(8, 384, 12, 64)]
FLOPS = {c: (i + 1) * 1000 for i, c in enumerate(LADDER)}


def scripted(psnrs: list[float], fps: list[float] | None = None):
    """flops, time_fps and short_run callables that answer from lists, plus the trained order."""
    trained = []
    by = {c: i for i, c in enumerate(LADDER)}

    def short_run(c):
        trained.append(c)
        return psnrs[by[c]], 10, 1.0

    timer = (lambda c: fps[by[c]]) if fps is not None else None
    return FLOPS.__getitem__, timer, short_run, trained


class TestMaxLossRule:
    """--max-loss keeps growing while a size pays, with patience, never taking a worse one."""

    def test_max_loss_stops_when_the_gain_falls_below_the_tolerance(self):
        flops, timer, run, trained = scripted([20.0, 22.0, 22.3])
        search = ss.SizeSearch(list(reversed(LADDER)), max_loss=0.5, patience=1)  # cheapest first
        assert search.run(flops, timer, run) == LADDER[1]
        assert trained == LADDER  # the third was needed to see the gain stall
        rec = search.record()
        assert rec["chosen"] == "D4W128K8S48" and "less than --max-loss 0.5" in rec["reason"]
        assert [t["psnr"] for t in rec["trials"]] == [20.0, 22.0, 22.3]

    def test_max_loss_takes_the_largest_when_every_step_pays(self):
        flops, timer, run, _ = scripted([20.0, 21.0, 22.0])
        assert ss.SizeSearch(LADDER, max_loss=0.5).run(flops, timer, run) == LADDER[2]

    def test_a_worse_larger_size_is_never_chosen(self):
        flops, timer, run, trained = scripted([22.0, 21.0, 25.0])
        assert ss.SizeSearch(LADDER, max_loss=0.5, patience=1).run(flops, timer, run) == LADDER[0]
        assert trained == LADDER[:2]

    def test_patience_looks_past_one_stall(self):
        """The default patience 2 trains on after one sub-tolerance step and finds the real gain."""
        flops, timer, run, trained = scripted([21.2, 21.25, 23.5])
        search = ss.SizeSearch(LADDER, max_loss=0.5)
        assert search.run(flops, timer, run) == LADDER[2] and trained == LADDER
        # Two stalls in a row stop it, and the cheapest within max_loss of the best is kept.
        flops, timer, run, trained = scripted([21.2, 21.25, 21.6])
        assert ss.SizeSearch(LADDER, max_loss=0.5).run(flops, timer, run) == LADDER[0]


class TestTargetRules:
    """--target-psnr takes the cheapest size reaching it; --target-fps skips slow sizes."""

    def test_target_psnr_takes_the_cheapest_size_reaching_it(self):
        flops, timer, run, trained = scripted([20.0, 23.0, 25.0])
        search = ss.SizeSearch(LADDER, target_psnr=22.5)
        assert search.run(flops, timer, run) == LADDER[1] and trained == LADDER[:2]
        flops, timer, run, _ = scripted([20.0, 21.0, 21.5])
        search = ss.SizeSearch(LADDER, target_psnr=30.0)
        assert search.run(flops, timer, run) == LADDER[2] and "no size reached" in search.reason

    def test_target_fps_never_trains_sizes_that_are_too_slow(self):
        flops, timer, run, trained = scripted([20.0, 22.0, 25.0], fps=[100.0, 40.0, 5.0])
        search = ss.SizeSearch(LADDER, target_fps=30.0)
        assert search.run(flops, timer, run) == LADDER[1]
        assert trained == LADDER[:2]
        assert "target-fps" in search.record()["trials"][2]["skipped"]

    def test_target_fps_out_of_reach_is_a_clear_error(self):
        flops, timer, run, _ = scripted([20.0, 22.0, 25.0], fps=[10.0, 5.0, 1.0])
        with pytest.raises(ss.SizeSearchError, match="no size reaches --target-fps 30"):
            ss.SizeSearch(LADDER, target_fps=30.0).run(flops, timer, run)


class TestExceptions:
    """Bad search options and ladder texts are refused, naming the flag."""

    @pytest.mark.parametrize("kwargs, words", [
        ({"max_loss": 0.0}, "--max-loss"), ({"max_loss": float("nan")}, "--max-loss"),
        ({"target_psnr": 20.0, "target_fps": 5.0}, "alternatives"), ({"target_fps": -1.0}, "--target-fps"),
        ({"patience": 0}, "--patience"),
    ])
    def test_bad_options(self, kwargs, words):
        with pytest.raises(ss.SizeSearchError, match=words):
            ss.SizeSearch(LADDER, **kwargs)

    @pytest.mark.parametrize("text", ["", "4x128x8", "4x128x8x0", "axbxcxd"])
    def test_bad_ladder_text(self, text):
        with pytest.raises(ss.SizeSearchError, match="--size-ladder"):
            ss.parse_ladder(text)


@pytest.mark.slow  # trains the chosen size: 25 s
class TestCliSizeAuto:
    """nerdf-train --size auto records its search and trains the size it chose."""

    def test_cli_size_auto_records_the_search_and_trains_the_chosen_size(self, tmp_path, scene_cache):
        out = tmp_path / "s.pt"
        cmd = [sys.executable, "-m", "nerdf.app.cli_train", "student", "--scene", "builtin:forward",
               "--scene-views", "8", "--scene-size", "32x24", "--cache", str(scene_cache),
               "-o", str(out), "--steps", "30", "--batch", "128", "--eval-every", "0", "--quiet",
               "--threads", "1", "--size", "auto", "--search-steps", "15",
               "--size-ladder", "1x16x2x16,2x32x4x16"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        metrics = json.loads((tmp_path / "s.pt.metrics.json").read_text())
        rec = metrics["size_search"]
        assert rec["rule"] == "max_loss" and len(rec["trials"]) >= 1
        assert all(t["fps"] > 0 and t["flops_per_ray"] > 0 for t in rec["trials"])
        chosen = next(t for t in rec["trials"] if t["size"] == rec["chosen"])
        assert metrics["config"]["student"]["width"] == chosen["width"]
        assert metrics["config"]["student"]["n_samples"] == chosen["n_samples"]
        assert rec["paper_default"]["flops_per_ray"] == 3022080
        assert rec["flops_saving_vs_paper_default"] == pytest.approx(
            rec["paper_default"]["flops_per_ray"] / rec["chosen_flops_per_ray"])
        assert metrics["steps"] == 30


@pytest.mark.slow  # trains the chosen encoding: 20 s
class TestEncodingSearch:
    """--search-encoding: fewer path points and octaves where they cost less than --max-loss."""

    def test_ladder_starts_with_the_given_encoding_and_only_gets_cheaper(self):
        ladder = ss.encoding_ladder(8, 10)
        assert ladder[0] == ss.Encoding(8, 10) and len(set(ladder)) == len(ladder)
        assert all(e.n_points <= 8 and e.pe_freqs <= 10 for e in ladder)
        assert {e.n_points for e in ladder} == {8, 4, 2} and {e.pe_freqs for e in ladder} == {10, 8, 6}
        assert ss.encoding_ladder(2, 2) == [ss.Encoding(2, 2)]

    def test_choice_is_the_cheapest_within_max_loss_of_the_own_encoding(self):
        trials = [{"encoding": ss.Encoding(8, 10), "flops_per_ray": 100, "psnr": 30.0},
                  {"encoding": ss.Encoding(4, 10), "flops_per_ray": 80, "psnr": 29.6},
                  {"encoding": ss.Encoding(2, 10), "flops_per_ray": 60, "psnr": 29.4},
                  {"encoding": ss.Encoding(8, 6), "flops_per_ray": 90, "psnr": 30.2}]
        assert ss.choose_encoding(trials, 0.5)["encoding"] == ss.Encoding(4, 10)
        assert ss.choose_encoding(trials, 0.1)["encoding"] == ss.Encoding(8, 6)
        with pytest.raises(ss.SizeSearchError):
            ss.choose_encoding([], 0.5)

    def test_cli_records_the_encoding_search_and_trains_its_choice(self, tmp_path, scene_cache):
        out = tmp_path / "s.pt"
        cmd = [sys.executable, "-m", "nerdf.app.cli_train", "student", "--scene",
               "builtin:forward", "--scene-views", "8", "--scene-size", "32x24", "--cache",
               str(scene_cache), "-o", str(out), "--steps", "10", "--batch", "128",
               "--eval-every", "0", "--quiet", "--threads", "1", "--size", "auto",
               "--search-steps", "10", "--size-ladder", "1x16x2x16", "--search-encoding",
               "--points", "4", "--pe-freqs", "4"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        metrics = json.loads((tmp_path / "s.pt.metrics.json").read_text())
        rec = metrics["size_search"]["encoding_search"]
        labels = [t["label"] for t in rec["trials"]]
        assert labels[0] == "N4L4" and set(labels) == {"N4L4", "N4L2", "N2L4", "N2L2"}
        chosen = next(t for t in rec["trials"] if t["label"] == rec["chosen"])
        student = metrics["config"]["student"]
        assert f"N{student['n_points']}L{student['pe_freqs']}" == rec["chosen"]
        assert metrics["size_search"]["chosen_flops_per_ray"] == chosen["flops_per_ray"]
        # The bytes that ship are counted beside the FLOPs: weights and the grid's planes.
        assert metrics["size_search"]["chosen_model_bytes"] == 4 * metrics["params"]
        assert all(t["model_bytes"] > 0 for t in metrics["size_search"]["trials"])
