"""Distillation end to end on the tiny built-in scene: it learns, it resumes after SIGKILL, it
refuses bad checkpoints, it stops cleanly on a non-finite loss, and two DDP ranks stay in sync."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from helpers.builtin_scenes import TINY
from nerdf.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from nerdf.train.distill import DistillConfig, HeldOut, TrainingError, distill, load_student
from nerdf.train.student import StudentConfig

SMALL = StudentConfig(depth=2, width=64, n_fourier=6, n_points=8, n_samples=32)


def held_out(dataset):
    cams, images = dataset.subset("test")
    depths = dataset.depths[dataset.split["test"]] if dataset.depths is not None else None
    return HeldOut(cams, images, depths)


def run(tiny_forward, out, steps, **kw):
    dataset, teacher = tiny_forward
    cfg = DistillConfig(steps=steps, batch_rays=512, eval_every=0, checkpoint_every=50,
                        warmup_steps=20, **kw)
    cams, _ = dataset.subset("train")
    return distill(teacher, cams, held_out(dataset), dataset.scene, SMALL, cfg, out)[0]


@pytest.mark.slow  # distils to a PSNR gain: 11 s
class TestDistillationLearns:
    """Distillation raises held-out PSNR and records gradient norms and clipping."""

    def test_distillation_measurably_improves_psnr(self, tiny_forward, tmp_path):
        before = run(tiny_forward, tmp_path / "s0.pt", 0)["held_out"]["psnr"]
        after = run(tiny_forward, tmp_path / "s.pt", 600)["held_out"]["psnr"]
        assert after > before + 3.0, (before, after)
        metrics = json.loads((tmp_path / "s.pt.metrics.json").read_text())
        assert metrics["steps"] == 600 and metrics["held_out"]["psnr"] == pytest.approx(after)
        assert "depth_abs_rel" in metrics["held_out"]
        # the gradient diagnostics of the seed study: a real norm, and the clip counted against it
        assert 0 < metrics["grad_norm_max"] < 1e3 and metrics["nonfinite_grad_steps"] == 0
        assert 0 <= metrics["clipped_steps"] <= 600

    def test_clipped_steps_count_where_the_norm_exceeds_the_clip(self, tiny_forward, tmp_path):
        tight = run(tiny_forward, tmp_path / "t.pt", 10, grad_clip=1e-6)
        assert tight["clipped_steps"] == 10 and tight["grad_norm_max"] > 1e-6
        off = run(tiny_forward, tmp_path / "o.pt", 10, grad_clip=0.0)
        assert off["clipped_steps"] == 0 and off["grad_norm_max"] > 0


class TestCheckpoints:
    """A checkpoint describes its model and scene; saving is atomic."""

    def test_checkpoint_describes_itself(self, tiny_forward, tmp_path):
        run(tiny_forward, tmp_path / "s.pt", 5)
        student, ckpt = load_student(tmp_path / "s.pt")
        assert ckpt["kind"] == "student" and ckpt["model"]["width"] == 64
        assert ckpt["scene"]["kind"] == "ndc" and ckpt["step"] == 5
        o, d = torch.zeros(4, 3), torch.tensor([[0.0, 0.0, -1.0]]).repeat(4, 1)
        assert torch.isfinite(student(o, d)["rgb"]).all()

    def test_atomic_save_leaves_no_temp_files(self, tmp_path):
        save_checkpoint(tmp_path / "c.pt", {"kind": "student", "model": {}, "scene": {}, "state_dict": {}})
        assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]


class TestSameSeedSameWeights:
    """Two runs with the same seed end with bit-identical weights."""

    def test_same_seed_same_weights(self, tiny_forward, tmp_path):
        run(tiny_forward, tmp_path / "a.pt", 20)
        run(tiny_forward, tmp_path / "b.pt", 20)
        a = load_checkpoint(tmp_path / "a.pt")["state_dict"]
        b = load_checkpoint(tmp_path / "b.pt")["state_dict"]
        assert all(torch.equal(a[k], b[k]) for k in a)


class TestBadCheckpointsRefused:
    """Truncated, foreign, wrong-version and code-running checkpoints are refused."""

    def test_truncated_checkpoint_is_refused(self, tiny_forward, tmp_path):
        run(tiny_forward, tmp_path / "s.pt", 2)
        data = (tmp_path / "s.pt").read_bytes()
        (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
        with pytest.raises(CheckpointError, match="cut.pt"):
            load_student(tmp_path / "cut.pt")

    def test_wrong_version_checkpoint_is_refused(self, tmp_path):
        torch.save({"nerdf_checkpoint": 99, "kind": "student"}, tmp_path / "v99.pt")
        with pytest.raises(CheckpointError, match="version 99"):
            load_checkpoint(tmp_path / "v99.pt")
        torch.save({"some": "dict"}, tmp_path / "foreign.pt")
        with pytest.raises(CheckpointError, match="not a nerdf checkpoint"):
            load_checkpoint(tmp_path / "foreign.pt")

    def test_pickle_that_runs_code_is_refused_and_never_runs(self, tmp_path):
        Evil.marker = tmp_path / "pwned"
        torch.save({"nerdf_checkpoint": 1, "payload": Evil()}, tmp_path / "evil.pt")
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path / "evil.pt")
        assert not Evil.marker.exists()


class Evil:
    def __reduce__(self):
        return (os.system, (f"touch {Evil.marker}",))


class TestNonFiniteLoss:
    """A non-finite loss stops training with a clear error, the checkpoint untouched."""

    def test_non_finite_loss_stops_with_clear_error_and_keeps_checkpoint(self, tiny_forward, tmp_path):
        dataset, teacher = tiny_forward
        out = tmp_path / "s.pt"
        run(tiny_forward, out, 50)
        good = out.read_bytes()

        class PoisonedTeacher:
            def render(self, o, d):
                r = teacher.render(o, d)
                r.rgb = torch.full_like(r.rgb, float("nan"))
                return r

        cams, _ = dataset.subset("train")
        cfg = DistillConfig(steps=100, batch_rays=256, eval_every=0, checkpoint_every=50)
        with pytest.raises(TrainingError, match="nan"):
            distill(PoisonedTeacher(), cams, held_out(dataset), dataset.scene, SMALL, cfg, out,
                    resume=True)
        assert out.read_bytes() == good


def _train_cmd(cache, out, steps, every=25):
    return [sys.executable, "-m", "nerdf.app.cli_train", "student", "--scene", "builtin:forward",
            "--cache", str(cache), "--scene-views", str(TINY["n_views"]),
            "--scene-size", f"{TINY['width']}x{TINY['height']}", "-o", str(out),
            "--steps", str(steps), "--depth", "2", "--width", "64", "--K", "6", "--points", "8",
            "--samples", "32", "--batch", "512", "--eval-every", "0", "--checkpoint-every",
            str(every), "--threads", "1", "--quiet"]


def _file_id(path: Path):
    """(inode, mtime) of a file, None if absent: os.replace gives every new checkpoint a new one."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def _kill_at_a_random_moment(proc, out: Path, rng: random.Random, timeout: float = 120.0) -> None:
    """SIGKILL ``proc`` at a random moment between two of its checkpoint saves.

    Waits until the checkpoint file has been replaced twice by this process (so every life makes
    progress), measures that save interval, then sleeps a random fraction of it: the kill lands
    mid-step, mid-evaluation or mid-save, wherever chance puts it.
    """
    seen, changes = _file_id(out), []
    deadline = time.monotonic() + timeout
    while len(changes) < 2:
        if proc.poll() is not None:
            pytest.fail(f"training ended before the kill (exit {proc.returncode}): "
                        f"{proc.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("no checkpoint progress within the timeout")
        now = _file_id(out)
        if now != seen:
            seen = now
            changes.append(time.monotonic())
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 1.0) * (changes[1] - changes[0]))
    assert proc.poll() is None, "training finished before the kill"
    proc.send_signal(signal.SIGKILL)
    proc.wait()


class TestResumeAfterSigkill:
    """A run SIGKILLed three times and resumed ends as an uninterrupted one does."""

    @pytest.mark.slow
    def test_sigkill_three_times_then_resume_matches_an_uninterrupted_run(self, scene_cache, tmp_path):
        """Issue 7 faults: killed at three random moments, resumed each time, the run finishes with
        the uninterrupted run's PSNR (same seed); every checkpoint left by a kill loads cleanly."""
        steps, every, kills = 100, 10, 3
        out = tmp_path / "run" / "s.pt"
        out.parent.mkdir()
        reference = tmp_path / "ref" / "ref.pt"
        reference.parent.mkdir()
        # The uninterrupted run goes alongside (it is independent; on a machine with a free core
        # that halves the wall time of the test).
        ref_proc = subprocess.Popen(_train_cmd(scene_cache, reference, steps, every),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        rng = random.Random(7)
        resumed_from, stderr = [], []
        for life in range(kills + 1):
            cmd = _train_cmd(scene_cache, out, steps, every) + (["--resume"] if life else [])
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            if life == kills:
                _, err = proc.communicate(timeout=600)
                assert proc.returncode == 0, err
                stderr.append(err)
                break
            _kill_at_a_random_moment(proc, out, rng)
            stderr.append(proc.stderr.read())
            # The checkpoint a kill leaves behind is whole: it loads, at a save boundary, ahead of
            # where this life started.
            ckpt = load_checkpoint(out, kind="student")
            killed_at = ckpt["step"]
            assert killed_at % every == 0 and killed_at < steps, killed_at
            assert killed_at >= (resumed_from[-1] if resumed_from else 0) + 2 * every
            resumed_from.append(killed_at)
        for k, at in enumerate(resumed_from):
            assert f"from step {at}" in stderr[k + 1], stderr[k + 1][-2000:]
        final = load_checkpoint(out, kind="student")
        assert final["step"] == steps
        # Only the finished outputs remain: temp files of saves that a kill interrupted are gone.
        assert sorted(p.name for p in out.parent.iterdir()) == ["s.pt", "s.pt.metrics.json"]

        _, ref_err = ref_proc.communicate(timeout=600)
        assert ref_proc.returncode == 0, ref_err
        a = json.loads((out.parent / "s.pt.metrics.json").read_text())["held_out"]["psnr"]
        b = json.loads((reference.parent / "ref.pt.metrics.json").read_text())["held_out"]["psnr"]
        same = all(torch.equal(final["state_dict"][k], v)
                   for k, v in load_checkpoint(reference)["state_dict"].items())
        print(f"\nkill-and-resume: killed at steps {resumed_from}, PSNR resumed {a:.4f} dB vs "
              f"uninterrupted {b:.4f} dB (difference {a - b:+.4f}), identical weights: {same}")
        assert abs(a - b) < 0.2, (a, b)


class TestDdp:
    """Two DDP ranks hold identical weights, each with its own ray stream."""

    @pytest.mark.slow
    def test_two_ddp_ranks_hold_identical_weights(self, scene_cache, tmp_path):
        worker = Path(__file__).parent / "helpers" / "ddp_worker.py"
        result = subprocess.run(
            [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
             "--master_port", str(29500 + os.getpid() % 1000), str(worker), str(scene_cache),
             str(tmp_path)],
            capture_output=True, text=True, timeout=600,
            env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert result.returncode == 0, result.stderr[-3000:]
        reports = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
        assert reports[0]["checksum"] == reports[1]["checksum"]
        assert reports[0]["first_pose"] != reports[1]["first_pose"]  # own OVS stream per rank
        assert reports[0]["max_abs_diff"] == 0.0
        assert (tmp_path / "ddp.pt").exists() and not (tmp_path / "ddp.pt.rank1").exists()
