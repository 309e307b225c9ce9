"""The ray bank and its teacher worker: the reuse bound holds, storage is compact and faithful,
a resumed run continues exactly, the worker thread stops on success, on a NaN stop and on
SIGTERM, and a bank beats a small replayed cache at equal steps."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter

import pytest
import torch

from helpers.builtin_scenes import TINY
from nerdf.train.checkpoint import load_checkpoint
from nerdf.train.distill import DistillConfig, HeldOut, TrainingError, TrainingInterrupted, distill
from nerdf.train.ray_bank import RayBank, bytes_per_ray, capacity_for, lockstep_chunk
from nerdf.train.student import StudentConfig
from nerdf.train.teacher_stream import TeacherStream

SMALL = StudentConfig(depth=2, width=64, n_fourier=6, n_points=8, n_samples=32)
M = 8


def fake_rays(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, M, generator=g).sort(dim=-1).values
    return (torch.randn(n, 3, generator=g), torch.randn(n, 3, generator=g),
            torch.rand(n, 3, generator=g), s, torch.rand(n, M, generator=g) * 50)


def teacher_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "nerdf-teacher" and t.is_alive()]


# -- the bank alone ------------------------------------------------------------------------------

class TestReuseBound:
    """No ray is handed out more than max_uses times; spent and most-used slots are reused."""

    @pytest.mark.parametrize("mining", [0.0, 0.5, 1.0])
    def test_no_ray_is_handed_out_more_often_than_the_bound(self, mining):
        bank = RayBank(capacity=300, vdc_samples=M, max_uses=3)
        g = torch.Generator().manual_seed(0)
        handed = Counter()
        for step in range(200):
            bank.insert(*fake_rays(40, step))
            while bank.available() < 64:
                bank.insert(*fake_rays(40, 10_000 + step))
            slots = bank.sample(64, g, mining=mining)
            assert len(set(slots.tolist())) == 64               # distinct rays within a batch
            handed.update(bank.serial[slots].tolist())          # serial = the ray's identity
            bank.record_errors(slots, torch.rand(64, generator=g))
        assert max(handed.values()) <= 3
        stats = bank.stats()
        assert stats["most_uses_of_a_ray"] <= 3
        assert stats["rays_handed_out"] == 200 * 64 == sum(handed.values())
        assert stats["reuse_factor"] == pytest.approx(stats["rays_handed_out"] / stats["fresh_rays"], abs=1e-3)

    def test_spent_slots_are_refilled_before_new_storage_is_touched(self):
        bank = RayBank(capacity=1000, vdc_samples=M, max_uses=1)
        g = torch.Generator().manual_seed(0)
        for i in range(50):
            bank.insert(*fake_rays(16, i))
            bank.sample(16, g)
        # each batch spends every ray it inserted, so the bank never grows past one chunk's slots
        assert bank.high_water == 16
        assert bank.stats()["fresh_rays"] == 800

    def test_a_full_bank_evicts_the_most_used_live_rays_first(self):
        bank = RayBank(capacity=8, vdc_samples=M, max_uses=5)
        g = torch.Generator().manual_seed(0)
        bank.insert(*fake_rays(8, 0))
        used = bank.sample(4, g)                    # these 4 have one use, the others none
        slots = bank.insert(*fake_rays(4, 1))
        assert sorted(slots.tolist()) == sorted(used.tolist())


class TestStorage:
    """The bank stores rays compactly (300 bytes at 64 samples) and gives them back faithfully."""

    def test_storage_is_compact_and_faithful(self):
        bank = RayBank(capacity=64, vdc_samples=M, max_uses=2)
        o, d, rgb, s, sigma = fake_rays(64, 3)
        bank.insert(o, d, rgb, s, sigma)
        batch = bank.batch(torch.arange(64))
        assert torch.equal(batch["rays_o"], o) and torch.equal(batch["rays_d"], d)
        assert (batch["rgb"] - rgb).abs().max() < 1e-3
        assert (batch["s"] - s).abs().max() < 5e-4
        normalised = sigma / sigma.sum(-1, keepdim=True)
        assert (batch["sigma"] - normalised).abs().max() < 1e-3
        assert batch["sigma"].sum(-1).sub(1).abs().max() < 1e-2
        assert bytes_per_ray(64) == 300 and capacity_for(1, 64) == 2 ** 20 // 300


class TestExceptions:
    """Bad sizes, shapes and limits are refused with a message naming the problem."""

    def test_exception_cases_name_the_problem(self):
        bank = RayBank(capacity=16, vdc_samples=M, max_uses=2)
        bank.insert(*fake_rays(8, 0))
        with pytest.raises(ValueError, match="only 8 available"):
            bank.sample(9, torch.Generator())
        with pytest.raises(ValueError, match="shape"):
            bank.insert(*fake_rays(4, 1)[:3], torch.rand(4, M + 1), torch.rand(4, M + 1))
        with pytest.raises(ValueError, match="max_uses"):
            RayBank(16, M, max_uses=0)
        with pytest.raises(ValueError, match="MB"):
            capacity_for(0, M)
        assert lockstep_chunk(2048, 4) == 512 and lockstep_chunk(10, 4) == 3


class TestStateRoundTrip:
    """A saved and restored bank hands out the same later batches."""

    def test_state_round_trip_gives_identical_later_batches(self):
        def fill(bank, g):
            for i in range(6):
                bank.insert(*fake_rays(64, i))
                bank.sample(48, g)

        a, ga = RayBank(256, M, 3), torch.Generator().manual_seed(1)
        fill(a, ga)
        state = a.state_dict()
        b, gb = RayBank(256, M, 3), torch.Generator().manual_seed(1)
        assert b.load_state_dict(state)
        gb.set_state(ga.get_state())
        for i in range(5):
            for bank in (a, b):
                bank.insert(*fake_rays(32, 100 + i))
            sa, sb = a.sample(40, ga), b.sample(40, gb)
            assert torch.equal(a.serial[sa], b.serial[sb])
            assert torch.equal(a.batch(sa)["rgb"], b.batch(sb)["rgb"])
        # a live set above the byte limit keeps only the counters: the resumed bank starts empty
        big = a.state_dict(max_bytes=1)
        assert a.state_dict()["rays"]["rgb"].shape[0] == a.available()   # live rays only
        assert big["rays"] is None and not RayBank(256, M, 3).load_state_dict(big)


# -- the teacher stream ----------------------------------------------------------------------------

class TestTeacherStream:
    """A teacher stream's chunk depends only on its index and seed."""

    def test_stream_chunks_depend_only_on_their_index(self, tiny_forward):
        dataset, teacher = tiny_forward
        cams, _ = dataset.subset("train")
        stream = TeacherStream(teacher, cams, "forward", 64, 4, M, seed=3)
        again = TeacherStream(teacher, cams, "forward", 64, 4, M, seed=3)
        c5 = stream.chunk(5)
        stream.chunk(0)
        assert torch.equal(c5.rays_o, again.chunk(5).rays_o) and torch.equal(c5.rgb, again.chunk(5).rgb)
        assert not torch.equal(c5.rays_d, stream.chunk(6).rays_d)
        assert c5.s.shape == (64, M) and c5.sigma.shape == (64, M)


# -- distillation with the bank --------------------------------------------------------------------

def held_out(dataset):
    cams, images = dataset.subset("test")
    return HeldOut(cams, images)


def distil(tiny_forward, out, steps, resume=False, teacher=None, progress=None, **kw):
    dataset, analytic = tiny_forward
    cams, _ = dataset.subset("train")
    cfg = DistillConfig(steps=steps, batch_rays=256, eval_every=0, checkpoint_every=10,
                        warmup_steps=10, **kw)
    return distill(teacher or analytic, cams, held_out(dataset), dataset.scene, SMALL, cfg, out,
                   resume=resume, progress=progress)


@pytest.mark.slow  # interrupted and resumed training: 4 s
class TestInterruptAndResume:
    """A run stopped by SIGTERM checkpoints its step, stops the worker, resumes exactly."""

    def test_resumed_run_matches_the_uninterrupted_one_exactly(self, tiny_forward, tmp_path):
        whole, _ = distil(tiny_forward, tmp_path / "whole.pt", 30)

        def sigterm_at_step_20(step, total, info):
            if step == 20:
                os.kill(os.getpid(), signal.SIGTERM)   # handled: the run stops at this step

        with pytest.raises(TrainingInterrupted, match="step 20"):
            distil(tiny_forward, tmp_path / "part.pt", 30, progress=sigterm_at_step_20)
        assert not teacher_threads()
        ckpt = load_checkpoint(tmp_path / "part.pt", kind="student")
        assert ckpt["step"] == 20
        assert ckpt["rng"]["source"]["bank"]["rays"] is not None      # the live rays were kept
        resumed, _ = distil(tiny_forward, tmp_path / "part.pt", 30, resume=True)
        a = load_checkpoint(tmp_path / "whole.pt")["state_dict"]
        b = load_checkpoint(tmp_path / "part.pt")["state_dict"]
        assert all(torch.equal(a[k], b[k]) for k in a)
        assert resumed["held_out"]["psnr"] == whole["held_out"]["psnr"]
        assert not teacher_threads()

    @pytest.mark.slow
    def test_sigterm_checkpoints_the_step_stops_the_worker_and_resumes(self, scene_cache, tmp_path):
        out = tmp_path / "s.pt"
        cmd = [sys.executable, "-m", "nerdf.app.cli_train", "student", "--scene", "builtin:forward",
               "--cache", str(scene_cache), "--scene-views", str(TINY["n_views"]),
               "--scene-size", f"{TINY['width']}x{TINY['height']}", "-o", str(out), "--steps", "100000",
               "--depth", "2", "--width", "32", "--K", "4", "--points", "4", "--samples", "16",
               "--batch", "256", "--eval-every", "0", "--checkpoint-every", "20", "--threads", "1",
               "--quiet"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not out.exists():   # the loop is running (and the handler installed) once it saved
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            assert time.monotonic() < deadline, "no checkpoint within 2 minutes"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)   # a stuck worker thread would hang here
        assert proc.returncode == 130, err[-2000:]
        assert "SIGTERM" in err and "Traceback" not in err
        ckpt = load_checkpoint(out, kind="student")   # written at the step the signal ended
        stopped_at = ckpt["step"]
        assert 20 <= stopped_at < 100000
        resumed = subprocess.run([*cmd[:cmd.index("--steps") + 1], str(stopped_at + 5),
                                  *cmd[cmd.index("--steps") + 2:], "--resume"],
                                 capture_output=True, text=True, timeout=120)
        assert resumed.returncode == 0, resumed.stderr[-2000:]
        assert f"from step {stopped_at}" in resumed.stderr
        assert json.loads(resumed.stdout.splitlines()[0])["steps"] == stopped_at + 5


class TestBankMetrics:
    """The metrics record the bank's use and the student's gap to the teacher."""

    def test_metrics_record_the_bank_and_the_gap_to_the_teacher(self, tiny_forward, tmp_path):
        metrics, _ = distil(tiny_forward, tmp_path / "s.pt", 20, bank_max_uses=4)
        bank = metrics["ray_bank"]
        assert bank["rays_handed_out"] == 20 * 256
        assert bank["fresh_rays"] == (4 * 4 + 20) * lockstep_chunk(256, 4)   # warm-up + one a step
        assert bank["most_uses_of_a_ray"] <= 4 and bank["reuse_factor"] <= 4
        assert 0 < bank["teacher_share_of_wall"] < 1 and bank["teacher_seconds"] > 0
        gap = metrics["held_out"]["psnr"] - metrics["teacher_held_out_psnr"]
        assert metrics["student_minus_teacher_db"] == pytest.approx(gap, abs=1e-3) and gap < 0
        on_disk = json.loads((tmp_path / "s.pt.metrics.json").read_text())
        assert on_disk["student_minus_teacher_db"] == metrics["student_minus_teacher_db"]
        assert not teacher_threads()


class TestWorkerStops:
    """The teacher worker stops on a non-finite loss, and its errors reach the trainer."""

    def test_worker_stops_when_the_loss_goes_non_finite(self, tiny_forward, tmp_path):
        dataset, teacher = tiny_forward

        class PoisonedTeacher:
            def render(self, o, d):
                r = teacher.render(o, d)
                r.rgb = torch.full_like(r.rgb, float("nan"))
                return r

        with pytest.raises(TrainingError, match="nan"):
            distil(tiny_forward, tmp_path / "s.pt", 50, teacher=PoisonedTeacher())
        time.sleep(0.3)
        assert not teacher_threads()

    def test_teacher_errors_reach_the_trainer(self, tiny_forward, tmp_path):
        class BrokenTeacher:
            def render(self, o, d):
                raise RuntimeError("teacher exploded")

        with pytest.raises(RuntimeError, match="teacher exploded"):
            distil(tiny_forward, tmp_path / "s.pt", 5, teacher=BrokenTeacher())
        assert not teacher_threads()


@pytest.mark.slow  # two training runs: 24 s
class TestBankBeatsReplayedCache:
    """At equal steps the bank beats a small cache of replayed rays."""

    def test_bank_beats_a_small_replayed_cache_at_equal_steps(self, tiny_forward, tmp_path, monkeypatch):
        """The old --teacher-cache 4: four batches of rays replayed for the whole run. Emulated by a
        stream whose chunks repeat after four batches' worth: the bound counts uses per insertion, so
        the same 1,024 rays come back again and again, ~100 uses each over the run."""
        steps = 400
        bank, _ = distil(tiny_forward, tmp_path / "bank.pt", steps, bank_max_uses=4)
        original = TeacherStream.generator
        chunks_per_cache = 4 * 4  # 4 batches of 256 rays in chunks of 64
        monkeypatch.setattr(TeacherStream, "generator",
                            lambda self, index: original(self, index % chunks_per_cache))
        cache, _ = distil(tiny_forward, tmp_path / "cache.pt", steps, bank_max_uses=4)
        print(f"\nbank {bank['held_out']['psnr']:.2f} dB vs 4-batch cache "
              f"{cache['held_out']['psnr']:.2f} dB")
        assert bank["held_out"]["psnr"] > cache["held_out"]["psnr"] + 0.3


class TestDistillVariants:
    """The final fine-tune and a teacher coarser than the VDC both distil."""

    def test_final_finetune_trains_on_the_training_pixels(self, tiny_forward, tmp_path):
        dataset, _ = tiny_forward
        cams, images = dataset.subset("train")
        with pytest.raises(ValueError, match="train_images"):
            distil(tiny_forward, tmp_path / "x.pt", 10, finetune=0.2)
        metrics, _ = distill(tiny_forward[1], cams, held_out(dataset), dataset.scene, SMALL,
                             DistillConfig(steps=50, batch_rays=256, eval_every=0, checkpoint_every=0,
                                           finetune=0.2), tmp_path / "f.pt", train_images=images)
        assert metrics["finetune_steps"] == 10      # the last 20 % of 50 steps
        assert metrics["ray_bank"]["rays_handed_out"] == 40 * 256

    def test_teacher_steps_interleaved_in_the_finetune(self, tiny_forward, tmp_path):
        """finetune_teacher_every=2: half the final phase's steps still take the teacher's rays."""
        dataset, _ = tiny_forward
        cams, images = dataset.subset("train")
        metrics, _ = distill(tiny_forward[1], cams, held_out(dataset), dataset.scene, SMALL,
                             DistillConfig(steps=50, batch_rays=256, eval_every=0, checkpoint_every=0,
                                           finetune=0.2, finetune_teacher_every=2),
                             tmp_path / "f.pt", train_images=images)
        assert metrics["finetune_steps"] == 5       # steps 40..49, every other one on the photos
        assert metrics["ray_bank"]["rays_handed_out"] == 45 * 256
        with pytest.raises(ValueError, match="finetune_teacher_every"):
            distil(tiny_forward, tmp_path / "y.pt", 10, finetune_teacher_every=-1)

    def test_a_teacher_with_fewer_samples_than_the_vdc_asks_for_still_distils(self, tiny_forward, tmp_path):
        _, analytic = tiny_forward

        class CoarseTeacher:   # renders 32 samples a ray; the VDC's default asks for 64
            def render(self, o, d):
                r = analytic.render(o, d)
                r.s, r.sigma_s = r.s[:, ::8], r.sigma_s[:, ::8]
                return r

        metrics, _ = distil(tiny_forward, tmp_path / "s.pt", 5, teacher=CoarseTeacher())
        assert metrics["steps"] == 5
