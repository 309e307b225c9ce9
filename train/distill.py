"""Distil a NeRDF (or NeLF) student from a teacher: online view sampling + volume density constraint.

One step:
    1. A background thread keeps rendering teacher rays (train/teacher_stream.py): OVS draws new
       poses from the training-pose distribution and random rays of them (``--no-ovs``: random
       training cameras instead); the teacher gives their colour and its density at its sample
       positions s. They go into a bounded ray bank (train/ray_bank.py) that never hands a ray
       out more than ``bank_max_uses`` times; each step takes its 2048 rays from the bank.
    2. The student renders the same rays; loss = |rgb_s - rgb_t|^2
       + vdc_weight * mean_j (sigma_s(s_j)/sum sigma_s - sigma_t(s_j)/sum sigma_t)^2,
       where sigma_s is decoded from the student's Fourier series at the teacher's s_j: the VDC
       constrains exactly the density that is rendered.
    3. Adam, lr warm-up then exponential decay, gradient clipping.

Checkpoints (atomic, periodic, and on SIGTERM) hold weights, optimiser, step, elapsed time, every
random generator's state, the teacher stream's position and the bank's live rays, so
``resume=True`` continues a killed run exactly where its checkpoint was.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel

from nerdf.runtime.cameras import camera_rays
from nerdf.runtime.contract import SceneInfo
from nerdf.train import compositing as comp
from nerdf.train.batches import BankedBatches, PixelBatches
from nerdf.train.checkpoint import (
    CheckpointError,
    build_checkpoint,
    check_writable,
    load_checkpoint,
    save_checkpoint,
    write_json,
)
from nerdf.train.device import mixed_precision, pick_device
from nerdf.train.distributed import Dist, broadcast_flag
from nerdf.train.evaluation import evaluate_views, weight_statistics
from nerdf.train.student import Student, StudentConfig
from nerdf.train.teacher_features import init_from_teacher
from nerdf.train.teacher_stream import teacher_device
from nerdf.train.teachers import interval_lengths


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, incompatible resume, ...); message says why."""


class TrainingInterrupted(KeyboardInterrupt):
    """SIGTERM stopped the run at a step boundary, after writing a checkpoint of that step."""


@contextlib.contextmanager
def stop_on_sigterm():
    """Within the block, SIGTERM sets a flag (read by the returned callable) instead of killing
    the process, so the training loop can stop at a step boundary with a checkpoint. Outside the
    main thread (where handlers cannot be installed) the flag simply stays False."""
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield flag.is_set
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: flag.set())
    try:
        yield flag.is_set
    finally:
        signal.signal(signal.SIGTERM, previous)


def teacher_held_out(teacher, held_out: HeldOut) -> dict:
    """The teacher's PSNR on the student's held-out views (the reference for the gap).

    Its render runs once per distillation, after training; a teacher checkpoint's own test score
    may be on other views, or its render may differ (an analytic field is not its images).
    """
    device = teacher_device(teacher)
    try:
        return evaluate_views(lambda o, d: teacher.render(o.to(device), d.to(device)),
                              held_out.cameras, held_out.images, keep_depths=True)
    except (AttributeError, TypeError):  # a teacher that cannot render whole views
        return {}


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
    bank_mb: float = 256.0             # ray bank memory bound (MiB); see train/ray_bank.py
    bank_max_uses: int = 4             # no teacher ray is handed out more often than this
    bank_refill: str = "lockstep"      # lockstep (deterministic per seed) or adaptive
    teacher_threads: int | None = None  # torch threads of the teacher worker (None: 1)
    mining: float = 0.0                # fraction of each batch drawn by the student's error
    finetune: float = 0.0              # final fraction of the budget on the real training pixels
    # In that final fraction, every k-th step still takes the teacher's rays (colour + VDC), so
    # the density keeps the teacher's shape while the photos sharpen the colour; 0: photos only.
    finetune_teacher_every: int = 0
    seed: int = 0
    device: str = "auto"               # auto: CUDA when present (train/device.py)
    score_teacher: bool = True         # also score the teacher on the held-out views (the gap)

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


def _rig(scene: SceneInfo) -> str:
    return "forward" if scene.kind == "ndc" else "orbit"


class NonFiniteLoss(TrainingError):
    """A step's loss was NaN or infinite; raised before the backward, so the weights are as the
    previous step left them."""

    def __init__(self, value: float) -> None:
        super().__init__(f"loss became {value}")
        self.value = value


@dataclass
class StepResult:
    """What one distillation step leaves for the loop's bookkeeping."""

    loss: torch.Tensor        # the total loss (colour + VDC)
    rgb_loss: torch.Tensor    # the colour MSE alone (the progress bar's PSNR)
    ray_error: torch.Tensor   # [B] each ray's colour error (hard-ray mining's priority)
    grad_norm: float          # the gradient's norm before clipping (nan/inf when it is not finite)


def grad_norm(student: Student, grad_clip: float) -> float:
    """The gradient's norm, clipped to ``grad_clip`` when that is > 0.

    The norm is taken every step (clipping or not) so the metrics can show whether the clip is
    doing anything: grad_norm_max and clipped_steps.
    """
    if grad_clip > 0:
        return float(torch.nn.utils.clip_grad_norm_(student.parameters(), grad_clip))
    return float(torch.linalg.vector_norm(torch.stack(
        [torch.linalg.vector_norm(p.grad) for p in student.parameters() if p.grad is not None])))


def distill_step(model: torch.nn.Module, student: Student, optimiser: torch.optim.Optimizer,
                 batch: dict, cfg: DistillConfig, *, jitter: torch.Generator, use_bf16: bool,
                 photos: bool = False) -> StepResult:
    """One optimisation step on one batch (tensors on the student's device).

    The student (``model``: itself, or its DistributedDataParallel wrapper) renders the batch's
    rays with jittered samples; loss = colour MSE + vdc_weight x VDC at the teacher's sample
    positions (fourier head only, and not on ``photos``: real pixels carry no teacher density);
    backward, the gradient norm (clipped by grad_clip), Adam. Raises NonFiniteLoss before the
    backward when the loss is not finite. The learning rate is the caller's to set.
    """
    with torch.autocast(batch["rays_o"].device.type, dtype=torch.bfloat16, enabled=use_bf16):
        out = model(batch["rays_o"], batch["rays_d"], jitter=True, generator=jitter)
    ray_error = ((out["rgb"].float() - batch["rgb"]) ** 2).mean(dim=-1)   # [B]
    rgb_loss = ray_error.mean()
    loss = rgb_loss
    if student.config.head == "fourier" and cfg.vdc_weight > 0 and not photos:
        sigma = student.density_at(out["coeffs"], batch["s"])
        loss = loss + cfg.vdc_weight * vdc_loss(sigma, batch["sigma"])
    if not torch.isfinite(loss):
        raise NonFiniteLoss(loss.item())
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    norm = grad_norm(student, cfg.grad_clip)
    optimiser.step()
    return StepResult(loss, rgb_loss, ray_error, norm)


def distill(teacher, train_cameras: list, held_out: HeldOut, scene: SceneInfo,
            student_config: StudentConfig, cfg: DistillConfig, out_path: str | Path,
            resume: bool = False, dist: Dist = Dist(), progress: Callable | None = None,
            extra_metrics: dict | None = None, log: Callable[[str], None] = lambda m: None,
            train_images=None, teacher_psnr: float | None = None) -> tuple[dict, Student]:
    """Train a student and write ``out_path`` (checkpoint) and ``<out_path>.metrics.json``.

    Args:
        teacher: has ``render(rays_o, rays_d) -> TeacherRender`` (train/teachers.py).
        train_cameras: training cameras only: OVS is fitted to these.
        train_images: their images [n, H, W, 3], needed only for the final fine-tune
            (``cfg.finetune`` > 0).
        teacher_psnr: the teacher's PSNR on exactly these held-out views when the caller already
            has it (the main job scores its teacher on them): the gap then needs no second render.
        held_out: test cameras/images (and depths) for evaluation.
        progress: ``progress(step, total, info: dict)`` called every few steps (a tqdm bar).
    Returns:
        (the metrics dictionary written next to the checkpoint, the trained student of this rank).
    """
    out_path = Path(out_path)
    _check_request(cfg, train_images)
    check_writable(out_path)  # an unwritable -o fails now, not at the first checkpoint
    run = _start(teacher, train_cameras, train_images, held_out, scene, student_config, cfg,
                 out_path, resume, dist, log)
    _train(run, progress)
    metrics = _final_metrics(run, teacher, teacher_psnr, extra_metrics)
    run.checkpoint(metrics)
    if dist.is_main:
        write_json(out_path.with_name(out_path.name + ".metrics.json"), metrics)
    return metrics, run.student.cpu()   # callers export or score it on the CPU


@dataclass
class _Run:
    """One distillation in progress: the student, its optimiser and batches, the random
    generators, the clock (resumed runs count the time already trained) and the counters the
    metrics report."""

    cfg: DistillConfig
    scene: SceneInfo
    held_out: HeldOut
    out_path: Path
    dist: Dist
    device: torch.device
    student: Student
    model: torch.nn.Module            # the student, or its DistributedDataParallel wrapper
    optimiser: torch.optim.Optimizer
    source: BankedBatches
    pixels: PixelBatches | None       # the training images' pixels (the final fine-tune)
    jitter: torch.Generator
    use_bf16: bool
    step: int
    elapsed_before: float             # wall seconds trained before a resume
    cpu_before: float                 # CPU seconds likewise
    history: list                     # the periodic evaluations
    start: float = field(default_factory=time.monotonic)
    cpu_start: float = field(default_factory=time.process_time)
    last_loss: float = float("nan")
    step_times: list = field(default_factory=list)
    # over this run's steps (a resume restarts them)
    grad_max: float = 0.0
    clipped: int = 0
    bad_grads: int = 0
    finetune_steps: int = 0

    def elapsed(self) -> float:
        return self.elapsed_before + time.monotonic() - self.start

    def cpu_elapsed(self) -> float:
        """CPU time of the whole process (the teacher thread included): the training chart's
        clock."""
        return self.cpu_before + time.process_time() - self.cpu_start

    def budget_s(self) -> float | None:
        return self.cfg.minutes * 60.0 if self.cfg.minutes else None

    def progress_fraction(self) -> float:
        """How far through the budget (steps or minutes, whichever is further)."""
        total, budget_s = self.cfg.steps, self.budget_s()
        return max(self.step / total if total else 0.0,
                   self.elapsed() / budget_s if budget_s else 0.0)

    def done(self) -> bool:
        total, budget_s = self.cfg.steps, self.budget_s()
        over = (total is not None and self.step >= total) or \
            (budget_s is not None and self.elapsed() >= budget_s)
        return broadcast_flag(self.dist, over)

    def checkpoint(self, metrics: dict) -> None:
        """Save everything a resume needs (rank 0 only)."""
        if not self.dist.is_main:
            return
        save_checkpoint(self.out_path, build_checkpoint(
            "student", {"type": "student", **self.student.config.to_dict()}, self.scene.to_dict(),
            self.student.state_dict(), optimizer=self.optimiser.state_dict(), step=self.step,
            metrics={**metrics, "history": self.history},
            train={"elapsed": self.elapsed(), "cpu_elapsed": self.cpu_elapsed(),
                   "config": self.cfg.to_dict()},
            rng={"source": self.source.state(), "jitter": self.jitter.get_state(),
                 "torch": torch.get_rng_state(),
                 "pixels": self.pixels.generator.get_state() if self.pixels is not None else None}))

    def score(self, n_views: int | None, teacher_depths: list | None = None) -> dict:
        """evaluate_views of the student on the first ``n_views`` held-out views (None: all);
        depth is scored for the fourier head only (NeLF renders none)."""
        held_out, student, device = self.held_out, self.student, self.device
        student.eval()
        views = len(held_out.cameras) if n_views is None else min(n_views, len(held_out.cameras))
        fourier = student.config.head == "fourier"   # NeLF renders no depth
        depths = held_out.depths[:views] if held_out.depths is not None and fourier else None
        result = evaluate_views(lambda o, d: student(o.to(device), d.to(device)), held_out.cameras[:views],
                                held_out.images[:views], depths,
                                reference_depths=teacher_depths if fourier else None,
                                near=float(self.scene.near))
        student.train()
        return result


def _start(teacher, train_cameras: list, train_images, held_out: HeldOut, scene: SceneInfo,
           student_config: StudentConfig, cfg: DistillConfig, out_path: Path, resume: bool,
           dist: Dist, log: Callable[[str], None]) -> _Run:
    """The student (fresh, or restored from ``out_path`` with ``resume``), its optimiser, the
    teacher's ray stream and the random generators, on the chosen device; the clock starts."""
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    student = Student(student_config, scene).to(device)
    if student_config.grid == "vm" and not (resume and out_path.exists()):
        init_from_teacher(student.grid, teacher)   # start from what the teacher knows
    if device.type != "cpu" and isinstance(teacher, torch.nn.Module):
        teacher.to(device)   # a trained teacher renders on the GPU too (the bank stays in RAM)
    # Parameter groups may scale the schedule's rate (a feature grid learns at a higher one).
    # fused Adam: one kernel over all parameters (measured 3.1 -> 1.3 ms a step for D4 W256 and
    # 12.7 -> 4.9 ms for D8 W384; nerdf.bench.step_timing), same result to 1.5e-8.
    optimiser = torch.optim.Adam(student.parameter_groups(), lr=cfg.lr, fused=True)
    source = BankedBatches(teacher, train_cameras, _rig(scene), cfg, dist.rank)
    pixels = PixelBatches(train_cameras, train_images, cfg.seed, dist.rank) if cfg.finetune > 0 else None
    jitter = torch.Generator(device=device).manual_seed(cfg.seed * 1000 + dist.rank + 7)
    step, elapsed_before, cpu_before, history = 0, 0.0, 0.0, []

    if resume and out_path.exists():
        step, elapsed_before, cpu_before, history = _restore(
            out_path, student, optimiser, source, jitter, pixels, log)
        log(f"resuming {out_path} from step {step} ({elapsed_before:.0f} s already trained)")

    model = DistributedDataParallel(student) if dist.enabled else student
    use_bf16 = mixed_precision(device, cfg.bf16)  # in the metrics file
    return _Run(cfg, scene, held_out, out_path, dist, device, student, model, optimiser, source,
                pixels, jitter, use_bf16, step, elapsed_before, cpu_before, history)


def _train(run: _Run, progress: Callable | None) -> None:
    """Steps until the budget is spent. SIGTERM (an orchestrator stopping the job) ends the run
    at the next step boundary with a checkpoint, like the end of the budget, then raises
    TrainingInterrupted; the teacher worker is stopped either way."""
    run.student.train()
    with stop_on_sigterm() as stop_requested:
        try:
            while not run.done() and not stop_requested():
                t0 = time.monotonic()
                _record_step(run, _step(run), t0, progress)
                _periodic(run)
            if stop_requested():
                run.checkpoint({"loss": run.last_loss})
                raise TrainingInterrupted(f"stopped by SIGTERM at step {run.step}; {run.out_path} "
                                          "holds that step (continue with --resume)")
        finally:
            run.source.stop()


def _on_the_photos(run: _Run, progress_frac: float) -> bool:
    """Whether this step trains on the training photos: inside the final ``finetune`` fraction,
    except every ``finetune_teacher_every``-th step, which keeps the teacher's rays."""
    cfg = run.cfg
    if run.pixels is None or progress_frac < 1.0 - cfg.finetune:
        return False
    k = cfg.finetune_teacher_every
    return not (k and run.step % k == 0)


def _step(run: _Run) -> StepResult:
    """One step: the next batch (the teacher's rays, or the training pixels in the final
    fine-tune), the scheduled learning rate, distill_step; a non-finite loss stops the run."""
    cfg = run.cfg
    progress_frac = run.progress_fraction()
    photos = _on_the_photos(run, progress_frac)
    if photos:   # the final fine-tune on the training images
        batch, slots = run.pixels.next(cfg.batch_rays), None
        run.finetune_steps += 1
    else:
        batch, slots = run.source.next()
    batch = {k: v.to(run.device, non_blocking=True) for k, v in batch.items()}
    for group in run.optimiser.param_groups:
        group["lr"] = learning_rate(cfg, run.step, progress_frac) * group.get("lr_scale", 1.0)
    try:
        result = distill_step(run.model, run.student, run.optimiser, batch, cfg, jitter=run.jitter,
                              use_bf16=run.use_bf16, photos=photos)
    except NonFiniteLoss as err:
        raise TrainingError(f"loss became {err.value} at step {run.step}; stopping. The last "
                            f"good checkpoint {run.out_path} (if any) is left as it was") from None
    if slots is not None:
        run.source.bank.record_errors(slots, result.ray_error)   # hard-ray mining's priority
    return result


def _record_step(run: _Run, result: StepResult, t0: float, progress: Callable | None) -> None:
    """Count the step begun at ``t0`` (gradient norms, clipping, loss, time) and report progress
    every 10 steps."""
    norm = result.grad_norm
    if math.isfinite(norm):
        run.grad_max = max(run.grad_max, norm)
    else:
        run.bad_grads += 1
    run.clipped += int(run.cfg.grad_clip > 0 and norm > run.cfg.grad_clip)
    run.step += 1
    run.last_loss = float(result.loss.detach())   # waits for the device: the step's true time
    run.step_times.append(time.monotonic() - t0)
    if progress and (run.step % 10 == 0 or run.step == 1):
        rate = len(run.step_times[-50:]) / max(sum(run.step_times[-50:]), 1e-9)
        psnr = -10 * math.log10(max(float(result.rgb_loss.detach()), 1e-10))
        progress(run.step, run.cfg.steps, {"loss": f"{run.last_loss:.4f}", "psnr": f"{psnr:.2f}",
                                           "it/s": f"{rate:.1f}"})


def _periodic(run: _Run) -> None:
    """Every eval_every steps a held-out score into the history (rank 0), every
    checkpoint_every steps a checkpoint."""
    cfg, step = run.cfg, run.step
    if cfg.eval_every and step % cfg.eval_every == 0 and run.dist.is_main:
        ev = run.score(cfg.eval_views)
        run.history.append({"step": step, "seconds": round(run.elapsed(), 1),
                            "cpu_seconds": round(run.cpu_elapsed(), 1), "psnr": ev["psnr"]})
    if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
        run.checkpoint({"loss": run.last_loss})


def _final_metrics(run: _Run, teacher, teacher_psnr: float | None,
                   extra_metrics: dict | None) -> dict:
    """The metrics of the finished run: the budget spent, the final held-out score (all views)
    beside the teacher's, the ray bank's statistics, the weights along rays, the sizes."""
    train_seconds, train_cpu_seconds = run.elapsed(), run.cpu_elapsed()
    dist, student, held_out, cfg = run.dist, run.student, run.held_out, run.cfg
    if teacher_psnr is not None:
        teacher_score = {"psnr": float(teacher_psnr)}
    else:
        teacher_score = teacher_held_out(teacher, held_out) if dist.is_main and cfg.score_teacher else {}
    # The teacher's depth maps: how close the student's rendered geometry is to what it learns
    # from (real captures have no ground-truth depth).
    final = run.score(None, teacher_score.pop("depth_maps", None)) if dist.is_main else {}
    head = student.config.head
    weights = (head_weights(student, teacher, held_out.cameras[0], run.device)
               if dist.is_main and head == "fourier" and held_out.cameras else None)
    gap = (final["psnr"] - teacher_score["psnr"]) if teacher_score.get("psnr") is not None else None
    step_times = run.step_times
    return {
        "kind": "student", "head": head, "steps": run.step,
        "wall_seconds": round(train_seconds, 2), "cpu_seconds": round(train_cpu_seconds, 2),
        "precision": "bf16" if run.use_bf16 else "fp32",
        "device": str(run.device),
        "step_ms_median": round(1000 * float(np.median(step_times)), 2) if step_times else None,
        "final_loss": run.last_loss, "grad_norm_max": run.grad_max, "clipped_steps": run.clipped,
        "nonfinite_grad_steps": run.bad_grads,
        "held_out": {k: v for k, v in final.items() if k != "per_view"},
        "per_view": final.get("per_view"),
        # The student's loss against its teacher on the same held-out views (negative: worse).
        "teacher_held_out_psnr": teacher_score.get("psnr"),
        "student_minus_teacher_db": round(gap, 3) if gap is not None else None,
        "ray_bank": run.source.stats(train_seconds),
        "finetune_steps": run.finetune_steps,
        # Is the distribution used? The student's weights along held-out rays beside the
        # teacher's (evaluation.weight_statistics); None for NeLF, which has no weights.
        "weights": weights,
        "params": student.n_params(), "flops_per_ray": student.flops_per_ray(),
        "config": {"student": student.config.to_dict(), "train": cfg.to_dict()},
        "history": run.history, **(extra_metrics or {}),
    }


def _check_request(cfg: DistillConfig, train_images) -> None:
    """ValueError for a distillation that cannot run: no budget, or a fine-tune without images."""
    if cfg.steps is None and not cfg.minutes:
        raise ValueError("distillation needs a budget: steps or minutes")
    if not 0.0 <= cfg.finetune < 1.0:
        raise ValueError(f"finetune must be in [0, 1), got {cfg.finetune}")
    if cfg.finetune_teacher_every < 0:
        raise ValueError(f"finetune_teacher_every must be >= 0, got {cfg.finetune_teacher_every}")
    if cfg.finetune > 0 and train_images is None:
        raise ValueError("finetune > 0 needs the training images (train_images)")


def _restore(out_path: Path, student: Student, optimiser: torch.optim.Optimizer,
             source: BankedBatches, jitter: torch.Generator, pixels: PixelBatches | None,
             log: Callable[[str], None]) -> tuple[int, float, float, list]:
    """Load a checkpoint of this run (--resume) into the student, optimiser and every random
    generator. Returns (step, wall seconds trained, CPU seconds trained, evaluation history)."""
    ckpt = load_checkpoint(out_path, kind="student")
    if StudentConfig.from_dict(ckpt["model"]) != student.config:
        raise TrainingError(f"{out_path}: --resume with a different student configuration "
                            f"(checkpoint has {ckpt['model']})")
    student.load_state_dict(ckpt["state_dict"])
    optimiser.load_state_dict(ckpt["optimizer"])
    # "train_state": the key of checkpoints written before build_checkpoint
    run_state = ckpt.get("train") or ckpt["train_state"]
    source.load_state(ckpt["rng"]["source"], log)
    jitter.set_state(ckpt["rng"]["jitter"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    if pixels is not None and ckpt["rng"].get("pixels") is not None:
        pixels.generator.set_state(ckpt["rng"]["pixels"])
    return (int(ckpt["step"]), float(run_state["elapsed"]),
            float(run_state.get("cpu_elapsed", 0.0)), list(ckpt["metrics"].get("history", [])))


@torch.no_grad()
def head_weights(student: Student, teacher, cam, device, max_rays: int = 8192) -> dict:
    """weight_statistics of the student's and the teacher's weights on (a lattice of) one
    held-out camera's rays; the teacher's part is left out if it cannot render rays."""
    o, d = camera_rays(cam)
    step = max(1, o.shape[0] // max_rays)
    o, d = torch.from_numpy(o[::step]), torch.from_numpy(d[::step])
    student.eval()
    out = {"student": weight_statistics(student(o.to(device), d.to(device))["weights"])}
    student.train()
    try:
        ref = teacher.render(o.to(teacher_device(teacher)), d.to(teacher_device(teacher)))
        out["teacher"] = weight_statistics(comp.compositing_weights(ref.sigma_s,
                                                                    interval_lengths(ref.s)))
    except (AttributeError, TypeError):
        pass
    return out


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
