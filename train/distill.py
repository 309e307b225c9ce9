"""Distil a NeRDF (or NeLF) student from a teacher: online view sampling + volume density constraint.

One step:
    1. OVS draws a new pose from the training-pose distribution and 2048 random rays of it
       (``--no-ovs``: a random training camera instead).
    2. The teacher renders the rays: colour, and its density at its sample positions s.
    3. The student renders the same rays; loss = |rgb_s - rgb_t|^2
       + vdc_weight * mean_j (sigma_s(s_j)/sum sigma_s - sigma_t(s_j)/sum sigma_t)^2,
       where sigma_s is decoded from the student's Fourier series at the teacher's s_j: the VDC
       constrains exactly the density that is rendered.
    4. Adam, lr warm-up then exponential decay, gradient clipping.

Checkpoints (atomic, periodic) hold weights, optimiser, step, elapsed time and every random
generator's state, so ``resume=True`` continues a killed run exactly where its checkpoint was.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel

from nerdf.runtime.contract import SceneInfo
from nerdf.train import compositing as comp
from nerdf.train.checkpoint import (CheckpointError, check_writable, load_checkpoint,
                                    save_checkpoint, write_json)
from nerdf.train.distributed import Dist, broadcast_flag
from nerdf.train.evaluation import evaluate_views
from nerdf.train.student import Student, StudentConfig
from nerdf.train.view_sampling import make_sampler, sample_rays


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, incompatible resume, ...); message says why."""


def bf16_is_fast() -> bool:
    """Whether bf16 autocast speeds the CPU student step up: only with AMX tiles.

    Measured with scripts/bench_step.py (D=8, W=384): on a CPU with AMX the bf16 step was 1.97x
    the fp32 one at equal accuracy; on an AVX-512 Xeon without AMX or VNNI it was 2.5x slower
    (1127 vs 455 ms), because autocast then only adds conversions.
    """
    return bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)())


@dataclass
class DistillConfig:
    steps: int | None = 20000
    minutes: float | None = None       # wall-clock budget; the run stops at whichever comes first
    batch_rays: int = 2048
    poses_per_batch: int = 16          # camera poses the batch's rays are drawn from
    lr: float = 5e-4                   # paper's learning rate
    lr_final: float = 5e-5             # exponential decay to this over the budget
    warmup_steps: int = 100
    grad_clip: float = 1.0
    vdc_weight: float = 0.1
    vdc_samples: int = 64              # teacher samples the VDC compares (strided subset)
    ovs: bool = True
    bf16: bool | None = None           # bf16 autocast of the MLP; None: where it is fast (bf16_is_fast)
    eval_every: int = 1000
    eval_views: int = 2                # held-out views scored periodically (all at the end)
    checkpoint_every: int = 500
    teacher_cache: int = 0             # >0: pre-render this many OVS batches and cycle over them
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "DistillConfig":
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})


@dataclass
class HeldOut:
    """What the student is scored on: test cameras with images (and depth when known)."""

    cameras: list
    images: np.ndarray
    depths: np.ndarray | None = None


def learning_rate(cfg: DistillConfig, step: int, progress: float) -> float:
    """Linear warm-up over warmup_steps, then lr * (lr_final / lr) ** progress."""
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_steps))
    return warm * cfg.lr * (cfg.lr_final / cfg.lr) ** min(1.0, progress)


def vdc_loss(student_sigma: torch.Tensor, teacher_sigma: torch.Tensor) -> torch.Tensor:
    """Volume density constraint: mean squared error between the along-ray normalised densities.

    Args: [R, M] densities at the same M positions. Each ray's densities are divided by their
    sum, so the loss compares shapes of the distributions, not their scale. The mean over rays
    and samples (not the per-ray sum) keeps the term on the scale of the colour MSE: with the sum,
    a surface's near-one-hot teacher distribution made the 0.1-weighted term ~30x the colour loss
    and slowed learning (measured: 22.5 vs 26.2 dB after 500 steps, D=4 W=128).
    """
    diff = comp.normalise_along_ray(student_sigma) - comp.normalise_along_ray(teacher_sigma)
    return (diff * diff).mean()


class BatchSource:
    """Rays and teacher targets for each step: OVS poses (or training cameras), optionally cached."""

    def __init__(self, teacher, train_cameras: list, rig: str, cfg: DistillConfig, rank: int) -> None:
        self.teacher = teacher
        self.cameras = train_cameras
        self.cfg = cfg
        self.sampler = make_sampler(train_cameras, rig) if cfg.ovs else None
        self.generator = torch.Generator().manual_seed(cfg.seed * 1000 + rank)
        self.cache: list[dict] | None = None

    def _pose(self):
        """One (template camera, c2w): an OVS draw, or a random training camera."""
        if self.sampler is not None:
            return self.sampler.template, self.sampler.sample(self.generator)
        index = int(torch.randint(len(self.cameras), (1,), generator=self.generator))
        return self.cameras[index], self.cameras[index].c2w

    def _fresh(self) -> dict:
        # The batch's rays come from several poses: one pose per step gives every gradient a
        # single viewpoint's bias.
        n_poses = max(1, min(self.cfg.poses_per_batch, self.cfg.batch_rays))
        counts = [self.cfg.batch_rays // n_poses + (i < self.cfg.batch_rays % n_poses)
                  for i in range(n_poses)]
        parts = [sample_rays(*self._pose(), n, self.generator) for n in counts]
        rays_o = torch.cat([p[0] for p in parts])
        rays_d = torch.cat([p[1] for p in parts])
        with torch.no_grad():
            target = self.teacher.render(rays_o, rays_d)
        stride = max(1, target.s.shape[1] // self.cfg.vdc_samples)
        return {"rays_o": rays_o, "rays_d": rays_d, "rgb": target.rgb.float(),
                "s": target.s[:, ::stride].float(), "sigma": target.sigma_s[:, ::stride].float()}

    def build_cache(self, log: Callable[[str], None] = lambda m: None) -> None:
        """Render the cached OVS batches once (a slow teacher's cost, paid up front)."""
        n = self.cfg.teacher_cache
        self.cache = []
        start = time.monotonic()
        for i in range(n):
            self.cache.append(self._fresh())
            if (i + 1) % max(1, n // 8) == 0 or i + 1 == n:
                log(f"teacher cache: {i + 1}/{n} batches rendered ({time.monotonic() - start:.0f} s)")

    def next(self) -> dict:
        if self.cfg.teacher_cache <= 0:
            return self._fresh()
        if self.cache is None:
            self.build_cache()
        return self.cache[int(torch.randint(len(self.cache), (1,), generator=self.generator))]

    def state(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


def _rig(scene: SceneInfo) -> str:
    return "forward" if scene.kind == "ndc" else "orbit"


def distill(teacher, train_cameras: list, held_out: HeldOut, scene: SceneInfo,
            student_config: StudentConfig, cfg: DistillConfig, out_path: str | Path,
            resume: bool = False, dist: Dist = Dist(), progress: Callable | None = None,
            extra_metrics: dict | None = None, log: Callable[[str], None] = lambda m: None
            ) -> tuple[dict, Student]:
    """Train a student and write ``out_path`` (checkpoint) and ``<out_path>.metrics.json``.

    Args:
        teacher: has ``render(rays_o, rays_d) -> TeacherRender`` (train/teachers.py).
        train_cameras: training cameras only: OVS is fitted to these.
        held_out: test cameras/images (and depths) for evaluation.
        progress: ``progress(step, total, info: dict)`` called every few steps (a tqdm bar).
    Returns:
        (the metrics dictionary written next to the checkpoint, the trained student of this rank).
    """
    out_path = Path(out_path)
    if cfg.steps is None and not cfg.minutes:
        raise ValueError("distillation needs a budget: steps or minutes")
    check_writable(out_path)  # an unwritable -o fails now, not at the first checkpoint
    torch.manual_seed(cfg.seed)
    student = Student(student_config, scene)
    # Parameter groups may scale the schedule's rate (a feature grid learns at a higher one).
    optimiser = torch.optim.Adam(student.parameter_groups(), lr=cfg.lr)
    source = BatchSource(teacher, train_cameras, _rig(scene), cfg, dist.rank)
    jitter = torch.Generator().manual_seed(cfg.seed * 1000 + dist.rank + 7)
    step, elapsed_before, history = 0, 0.0, []

    if resume and out_path.exists():
        ckpt = load_checkpoint(out_path, kind="student")
        if StudentConfig.from_dict(ckpt["model"]) != student_config:
            raise TrainingError(f"{out_path}: --resume with a different student configuration "
                                f"(checkpoint has {ckpt['model']})")
        student.load_state_dict(ckpt["state_dict"])
        optimiser.load_state_dict(ckpt["optimizer"])
        step, elapsed_before = int(ckpt["step"]), float(ckpt["train_state"]["elapsed"])
        history = list(ckpt["metrics"].get("history", []))
        source.load_state(ckpt["rng"]["source"])
        jitter.set_state(ckpt["rng"]["jitter"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        log(f"resuming {out_path} from step {step} ({elapsed_before:.0f} s already trained)")

    model = DistributedDataParallel(student) if dist.enabled else student

    def checkpoint(metrics: dict) -> None:
        if not dist.is_main:
            return
        save_checkpoint(out_path, {
            "kind": "student",
            "model": {"type": "student", **student_config.to_dict()},
            "scene": scene.to_dict(),
            "state_dict": student.state_dict(),
            "optimizer": optimiser.state_dict(),
            "step": step,
            "train_state": {"elapsed": elapsed(), "config": cfg.to_dict()},
            "rng": {"source": source.state(), "jitter": jitter.get_state(),
                    "torch": torch.get_rng_state()},
            "metrics": {**metrics, "history": history},
        })

    use_bf16 = bf16_is_fast() if cfg.bf16 is None else bool(cfg.bf16)  # in the metrics file
    start = time.monotonic()
    elapsed = lambda: elapsed_before + time.monotonic() - start
    budget_s = cfg.minutes * 60.0 if cfg.minutes else None
    total = cfg.steps
    last_loss, step_times = float("nan"), []
    grad_max, clipped, bad_grads = 0.0, 0, 0   # over this run's steps (a resume restarts them)

    def done() -> bool:
        over = (total is not None and step >= total) or (budget_s is not None and elapsed() >= budget_s)
        return broadcast_flag(dist, over)

    def score(n_views: int | None) -> dict:
        student.eval()
        views = len(held_out.cameras) if n_views is None else min(n_views, len(held_out.cameras))
        depths = held_out.depths[:views] if held_out.depths is not None and student_config.head == "fourier" else None
        result = evaluate_views(lambda o, d: student(o, d), held_out.cameras[:views],
                                held_out.images[:views], depths)
        student.train()
        return result

    if cfg.teacher_cache > 0 and step < (total or 1) and not (budget_s and elapsed() >= budget_s):
        source.build_cache(log)
    student.train()
    while not done():
        t0 = time.monotonic()
        batch = source.next()
        progress_frac = max(step / total if total else 0.0, elapsed() / budget_s if budget_s else 0.0)
        for group in optimiser.param_groups:
            group["lr"] = learning_rate(cfg, step, progress_frac) * group.get("lr_scale", 1.0)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
            out = model(batch["rays_o"], batch["rays_d"], jitter=True, generator=jitter)
        rgb_loss = torch.mean((out["rgb"].float() - batch["rgb"]) ** 2)
        loss = rgb_loss
        if student_config.head == "fourier" and cfg.vdc_weight > 0:
            sigma = student.density_at(out["coeffs"], batch["s"])
            loss = loss + cfg.vdc_weight * vdc_loss(sigma, batch["sigma"])
        if not torch.isfinite(loss):
            raise TrainingError(f"loss became {loss.item()} at step {step}; stopping. The last good "
                                f"checkpoint {out_path} (if any) is left as it was")
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        # The norm is taken every step (clipping or not) so the metrics can show whether the
        # clip is doing anything: grad_norm_max and clipped_steps.
        if cfg.grad_clip > 0:
            norm = float(torch.nn.utils.clip_grad_norm_(student.parameters(), cfg.grad_clip))
        else:
            norm = float(torch.linalg.vector_norm(torch.stack(
                [torch.linalg.vector_norm(p.grad) for p in student.parameters()
                 if p.grad is not None])))
        if math.isfinite(norm):
            grad_max = max(grad_max, norm)
        else:
            bad_grads += 1
        clipped += int(cfg.grad_clip > 0 and norm > cfg.grad_clip)
        optimiser.step()
        step += 1
        last_loss = float(loss.detach())
        step_times.append(time.monotonic() - t0)
        if progress and (step % 10 == 0 or step == 1):
            rate = len(step_times[-50:]) / max(sum(step_times[-50:]), 1e-9)
            progress(step, total, {"loss": f"{last_loss:.4f}",
                                   "psnr": f"{-10 * math.log10(max(float(rgb_loss.detach()), 1e-10)):.2f}",
                                   "it/s": f"{rate:.1f}"})
        if cfg.eval_every and step % cfg.eval_every == 0 and dist.is_main:
            ev = score(cfg.eval_views)
            history.append({"step": step, "seconds": round(elapsed(), 1), "psnr": ev["psnr"]})
        if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
            checkpoint({"loss": last_loss})

    train_seconds = elapsed()
    final = score(None) if dist.is_main else {}
    metrics = {
        "kind": "student", "head": student_config.head, "steps": step,
        "wall_seconds": round(train_seconds, 2), "precision": "bf16" if use_bf16 else "fp32",
        "step_ms_median": round(1000 * float(np.median(step_times)), 2) if step_times else None,
        "final_loss": last_loss, "grad_norm_max": grad_max, "clipped_steps": clipped,
        "nonfinite_grad_steps": bad_grads,
        "held_out": {k: v for k, v in final.items() if k != "per_view"},
        "per_view": final.get("per_view"),
        "params": student.n_params(), "flops_per_ray": student.flops_per_ray(),
        "config": {"student": student_config.to_dict(), "train": cfg.to_dict()},
        "history": history, **(extra_metrics or {}),
    }
    checkpoint(metrics)
    if dist.is_main:
        write_json(out_path.with_name(out_path.name + ".metrics.json"), metrics)
    return metrics, student


def load_student(path: str | Path) -> tuple[Student, dict]:
    """Rebuild a student from its checkpoint alone (config + scene + weights)."""
    ckpt = load_checkpoint(path, kind="student")
    try:
        config = StudentConfig.from_dict(ckpt["model"])
        scene = SceneInfo.from_dict(ckpt["scene"])
        student = Student(config, scene)
        student.load_state_dict(ckpt["state_dict"])
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        first = " ".join(str(err).split())[:300]  # one line: torch's messages span several
        raise CheckpointError(f"{path}: checkpoint does not describe a valid student ({first})") from None
    student.eval()
    return student, ckpt
