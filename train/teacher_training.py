"""Train a teacher radiance field (grid or NeRF) from a posed-image Dataset.

Protocol (what the metrics file reports):
- rays are drawn uniformly at random from the pixels of the TRAIN views only (a torch.Generator
  seeded with ``seed`` draws both the rays and the stratified sample jitter);
- loss: MSE on colour (NeRF: coarse + fine), plus total-variation priors on the grid planes;
- Adam; learning rates decay exponentially to ``lr_final_ratio`` of their start over the run;
- the run length is ``steps`` and/or ``minutes`` (training time, excluding evaluation and
  checkpoint writes); the grid's structure changes (upsampling, occupancy) happen at fixed
  fractions of that length, so a time-limited run follows the same schedule as a step-limited one;
- periodic evaluation: PSNR on the first ``eval_views`` TEST views at every ``eval_stride``-th
  pixel in each direction (a pixel lattice, so the ground truth is exact pixels, not resampled);
- final evaluation: PSNR on every TEST view at every ``final_eval_stride``-th pixel (1 = full
  resolution), reported as the mean of per-view PSNRs and as the PSNR of the pooled MSE;
- checkpoints are written atomically (``checkpoint.save_checkpoint``) every ``checkpoint_every_s``
  seconds and at the end; ``resume=True`` continues from one (weights, optimiser, generator and
  torch RNG states, step, elapsed training time, schedule position);
- a non-finite loss stops the run with ``TeacherTrainingError``, leaving the last good checkpoint.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from nerdf.runtime.cameras import Camera, rays_for_pixels
from nerdf.runtime.metrics import psnr_from_mse
from nerdf.train.checkpoint import (
    CheckpointError,
    build_checkpoint,
    check_writable,
    load_checkpoint,
    save_checkpoint,
    write_json,
)


class TeacherTrainingError(ValueError):
    """Training cannot go on (bad arguments, a non-finite loss, a checkpoint that does not fit)."""


# Chosen by measurement on llff_horns (see the report in the metrics file): batch 2048 and lr 0.08
# beat batch 4096 / lr 0.02 (TensoRF's values) by ~2 dB at equal CPU time early on. Weak priors:
# TV 0.03 and distortion 0.001 (not 0.1 and 0.01) gave +0.57 and +0.59 dB on horns at 30
# CPU-minutes (seeds 0 and 1; TV 0.01 the same, +0.58) and +1.10 / +1.98 dB on the main job's
# built-in scene at 4 (BENCHMARKS.md, issue 21, "A stronger teacher at the same budget").
GRID_TRAIN_DEFAULTS: dict[str, Any] = {
    "batch_rays": 2048,
    "lr": 0.08,               # grids
    "lr_network": 1e-3,       # basis + colour head
    "lr_final_ratio": 0.1,
    "tv_density": 0.03,
    "tv_app": 0.03,
    "tv_every": 4,            # TV prior every k steps, weighted by k (it touches every texel)
    "distortion": 0.001,      # weight of the weight-distortion prior (grid_teacher.distortion_loss)
    "upsample_at": [0.04, 0.08, 0.13, 0.2],     # fractions of the run
    "occupancy_at": [0.1, 0.2, 0.35, 0.5, 0.7],
    "occupancy_min_steps": 500,  # an update due earlier waits: a young field is all "empty"
    "samples_schedule": [[0.3, 96], [0.6, 128]],  # [fraction, samples per ray]
}
NERF_TRAIN_DEFAULTS: dict[str, Any] = {
    "batch_rays": 1024,
    "lr": 5e-4,
    "lr_network": 5e-4,
    "lr_final_ratio": 0.1,
    # bf16 autocast of the MLPs (CPU AMX): measured 2.2x faster steps on horns (6.5 vs 14 s CPU
    # per 1024-ray step); off by default so the reference recipe stays float32.
    "autocast_bf16": False,
}


# ----------------------------------------------------------------------------------------------
# Rays and evaluation


def camera_pixel_rays(cam: Camera, stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays through every stride-th pixel centre of a camera (row-major).

    Returns:
        rays_o [n, 3], rays_d [n, 3] float32 and the (rows, cols) index arrays of those pixels.
    """
    rows = np.arange(0, cam.height, stride)
    cols = np.arange(0, cam.width, stride)
    u, v = np.meshgrid(cols + 0.5, rows + 0.5, indexing="xy")
    o, d = rays_for_pixels(cam, u.ravel(), v.ravel())
    return o.astype(np.float32), d.astype(np.float32), (rows, cols)


def pixel_rays(cameras: list[Camera], images) -> tuple[Tensor, Tensor, Tensor]:
    """Every pixel of the given views: rays_o, rays_d, rgb, each [n, 3] float32 (row-major)."""
    os_, ds_, cs_ = [], [], []
    for cam, image in zip(cameras, images):
        o, d, _ = camera_pixel_rays(cam)
        os_.append(o)
        ds_.append(d)
        cs_.append(np.asarray(image, np.float32).reshape(-1, 3))
    return (torch.from_numpy(np.concatenate(os_)), torch.from_numpy(np.concatenate(ds_)),
            torch.from_numpy(np.concatenate(cs_)))


def training_rays(dataset) -> tuple[Tensor, Tensor, Tensor]:
    """All pixels of the train views: rays_o, rays_d, rgb, each [n, 3] float32."""
    if "train" not in dataset.split or not dataset.split["train"]:
        raise TeacherTrainingError(f"{dataset.root}: the dataset has no train views")
    train = dataset.split["train"]
    return pixel_rays([dataset.cameras[i] for i in train], [dataset.images[i] for i in train])


@torch.no_grad()
def render_view(model, cam: Camera, stride: int = 1, chunk: int = 8192) -> np.ndarray:
    """Render a camera's stride-th pixels with model.render; returns [h, w, 3] float32."""
    o, d, (rows, cols) = camera_pixel_rays(cam, stride)
    out = model.render(torch.from_numpy(o), torch.from_numpy(d))
    return out.rgb.clamp(0, 1).numpy().reshape(len(rows), len(cols), 3)


def evaluate(model, dataset, views: list[int], stride: int = 1) -> dict[str, Any]:
    """PSNR of the model on dataset views at every stride-th pixel.

    Returns {"psnr": mean per-view PSNR, "psnr_pooled": PSNR of the pooled MSE, "per_view": [...],
    "views": views, "stride": stride, "seconds": render time}.
    """
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    per_view, sq, count = [], 0.0, 0
    for i in views:
        pred = render_view(model, dataset.cameras[i], stride)
        gt = np.asarray(dataset.images[i], np.float32)[::stride, ::stride]
        err = float(np.square(pred - gt).mean())
        per_view.append(psnr_from_mse(err))
        sq += err * gt[..., 0].size
        count += gt[..., 0].size
    model.train(was_training)
    return {"psnr": float(np.mean(per_view)), "psnr_pooled": psnr_from_mse(sq / count),
            "per_view": per_view, "views": list(views), "stride": stride,
            "seconds": time.perf_counter() - t0}


# ----------------------------------------------------------------------------------------------
# Models and optimisers


def build_model(model_type: str, config: dict[str, Any], scene, seed: int):
    if model_type == "grid":
        from nerdf.train.grid_teacher import GridTeacher
        return GridTeacher(config, scene, seed=seed)
    if model_type == "nerf":
        from nerdf.train.nerf_teacher import NerfTeacher
        return NerfTeacher(config, scene, seed=seed)
    raise TeacherTrainingError(f"model_type must be 'grid' or 'nerf', got {model_type!r}")


def build_optimizer(model, model_type: str, opts: dict[str, Any]) -> torch.optim.Optimizer:
    if model_type == "grid":
        groups = [{"params": model.grid_parameters(), "lr": opts["lr"], "base_lr": opts["lr"]},
                  {"params": model.network_parameters(), "lr": opts["lr_network"],
                   "base_lr": opts["lr_network"]}]
        return _adam(groups, betas=(0.9, 0.99))
    groups = [{"params": list(model.parameters()), "lr": opts["lr"], "base_lr": opts["lr"]}]
    return _adam(groups, betas=(0.9, 0.999))


def _adam(groups, betas) -> torch.optim.Optimizer:
    # The fused CPU kernel is one pass over each parameter (the grids hold millions of numbers).
    try:
        return torch.optim.Adam(groups, betas=betas, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(groups, betas=betas)


def set_lr(optimizer: torch.optim.Optimizer, progress: float, final_ratio: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * final_ratio ** min(max(progress, 0.0), 1.0)


def _grid_res_at(stage: int, cfg: dict[str, Any], n_stages: int) -> list[int]:
    """Resolution after `stage` upsamplings: voxel count log-linear from res_init to res_final."""
    lo = np.asarray(cfg["res_init"], np.float64)
    hi = np.asarray(cfg["res_final"], np.float64)
    f = stage / max(n_stages, 1)
    return [int(round(v)) for v in np.exp(np.log(lo) * (1 - f) + np.log(hi) * f)]


def _distributed() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _all_reduce_grads(model, world: int) -> None:
    """Average gradients over ranks (manual, so the grid may change shape between steps)."""
    if world == 1:
        return
    for p in model.parameters():
        if p.grad is not None:
            torch.distributed.all_reduce(p.grad)
            p.grad /= world


# ----------------------------------------------------------------------------------------------
# The loop


def train_teacher(dataset, model_type: str = "grid", out_path: str | Path = "teacher.pt",
                  steps: int | None = None, minutes: float | None = None,
                  batch_rays: int | None = None, lr: float | None = None, seed: int = 0,
                  resume: bool = False, eval_every: int | None = None,
                  log: Callable[[str], Any] = print, config: dict[str, Any] | None = None,
                  train_options: dict[str, Any] | None = None, eval_views: int = 2,
                  eval_stride: int = 4, final_eval_stride: int = 1,
                  checkpoint_every_s: float = 120.0, clock: str = "wall") -> dict[str, Any]:
    """Train a teacher and write ``out_path`` (checkpoint) and ``<out_path>.metrics.json``.

    Args:
        dataset: a ``nerdf.train.datasets.Dataset`` (cameras, images, split, scene).
        model_type: "grid" or "nerf".
        out_path: checkpoint path (written atomically).
        steps / minutes: run length in optimiser steps and/or training minutes (at least one);
            with both the run stops at whichever comes first.
        batch_rays, lr: override the per-model defaults (GRID_TRAIN_DEFAULTS / NERF_TRAIN_DEFAULTS).
        seed: seeds model initialisation, ray sampling and jitter.
        resume: continue from out_path if it exists (its config and run length win).
        eval_every: steps between periodic evaluations (default: about 20 per run, >= 1).
        log: a print-like callable.
        config: model config overrides (GridTeacher / NerfTeacher config keys).
        train_options: overrides of the per-model training defaults.
        eval_views, eval_stride: periodic evaluation on the first eval_views test views.
        final_eval_stride: pixel stride of the final evaluation on all test views (1 = all pixels).
        checkpoint_every_s: wall seconds between periodic checkpoints.
        clock: what ``minutes`` counts: "wall" (training wall time) or "cpu" (this process's CPU
            time in training steps; steadier than wall time on a shared machine). Both are
            recorded either way.
    Returns:
        the metrics dict (also written as JSON).
    """
    _check_budget(out_path, steps, minutes, clock, resume)
    out_path = Path(out_path)
    check_writable(out_path)  # an unwritable -o fails now, not at the first checkpoint
    rank, world = _distributed()
    opts = _train_options(model_type, train_options, batch_rays, lr)
    run = _start(dataset, model_type, out_path, opts, steps, minutes, clock, seed, resume,
                 config, rank, world, log)

    rays_o, rays_d, colours = training_rays(dataset)
    test_views = list(dataset.split.get("test", []))
    run.periodic_views, run.eval_stride = test_views[:eval_views], eval_stride
    if eval_every is None:
        eval_every = max(1, (run.steps or 2000) // 20)
    log(f"teacher {model_type}: {rays_o.shape[0]} train rays from {len(dataset.split['train'])} "
        f"views, {run.model.n_params()} parameters, batch {opts['batch_rays']}, threads "
        f"{torch.get_num_threads()}, run {run.steps} steps / {run.minutes} min")

    wall0 = time.perf_counter()
    last_save = time.perf_counter()
    loss_ema = None
    state = run.state
    while run.progress() < 1.0:
        value, out = _train_step(run, rays_o, rays_d, colours, log)
        loss_ema = value if loss_ema is None else 0.95 * loss_ema + 0.05 * value
        if state["step"] % eval_every == 0:
            log(f"step {state['step']:6d}  train psnr(ema) {psnr_from_mse(loss_ema):.2f}  "
                f"{state['elapsed'] / state['step']:.3f} s/step "
                f"(cpu {state['cpu'] / state['step']:.3f})  "
                f"samples/ray density {out.get('n_density', 0) / opts['batch_rays']:.1f} "
                f"colour {out.get('n_colour', 0) / opts['batch_rays']:.1f}")
            run.periodic_eval(log)
        if time.perf_counter() - last_save > checkpoint_every_s:
            run.save()
            last_save = time.perf_counter()

    if not state["curve"] or state["curve"][-1][1] != state["step"]:
        run.periodic_eval(log)
    run.save()
    final = evaluate(run.model, dataset, test_views, final_eval_stride) if test_views else {}
    metrics = _final_metrics(run, final, test_views, final_eval_stride,
                             time.perf_counter() - wall0)
    if rank == 0:
        run.save(metrics)
        write_json(Path(str(out_path) + ".metrics.json"), metrics, indent=1)
        log(f"final test psnr {metrics['psnr_test']:.2f} dB after {state['step']} steps, "
            f"{state['elapsed']:.0f} s training; wrote {out_path}")
    return metrics


def _check_budget(out_path, steps, minutes, clock: str, resume: bool) -> None:
    """The run length and clock arguments (a resumed run may take its budget from out_path)."""
    if steps is None and minutes is None and not (resume and Path(out_path).is_file()):
        raise TeacherTrainingError("train_teacher: give steps and/or minutes")
    if steps is not None and int(steps) < 1:
        raise TeacherTrainingError(f"train_teacher: steps must be >= 1, got {steps}")
    if minutes is not None and not float(minutes) > 0:
        raise TeacherTrainingError(f"train_teacher: minutes must be > 0, got {minutes}")
    if clock not in ("wall", "cpu"):
        raise TeacherTrainingError(f"train_teacher: clock must be 'wall' or 'cpu', got {clock!r}")


def _train_options(model_type: str, train_options: dict[str, Any] | None,
                   batch_rays: int | None, lr: float | None) -> dict[str, Any]:
    """The per-model training defaults with the caller's overrides."""
    defaults = GRID_TRAIN_DEFAULTS if model_type == "grid" else NERF_TRAIN_DEFAULTS
    if model_type not in ("grid", "nerf"):
        raise TeacherTrainingError(f"model_type must be 'grid' or 'nerf', got {model_type!r}")
    opts = {**defaults, **(train_options or {})}
    unknown = set(opts) - set(defaults)
    if unknown:
        raise TeacherTrainingError(f"train_teacher: unknown train_options {sorted(unknown)}")
    if batch_rays is not None:
        opts["batch_rays"] = int(batch_rays)
    if lr is not None:
        opts["lr"] = float(lr)
    return opts


@dataclass
class _Run:
    """One training run's moving parts: what a step changes and what a checkpoint saves.

    ``state`` is the schedule position the checkpoint carries: "step", "elapsed" (training wall
    seconds), "cpu" (training CPU seconds), the grid's "upsampled" / "occupancy" /
    "samples_stage" counters, the evaluation "curve" / "curve_cpu", and the budget ("steps",
    "minutes", "clock").
    """

    dataset: Any
    model_type: str
    out_path: Path
    opts: dict[str, Any]
    seed: int
    rank: int
    world: int
    model: Any
    optimizer: torch.optim.Optimizer
    gen: torch.Generator
    state: dict[str, Any]
    steps: int | None
    minutes: float | None
    clock: str
    periodic_views: list[int] = field(default_factory=list)
    eval_stride: int = 4

    def progress(self) -> float:
        """How far through its budget the run is (>= 1: done)."""
        p = 0.0
        if self.steps is not None:
            p = max(p, self.state["step"] / self.steps)
        if self.minutes is not None:
            spent = self.state["elapsed" if self.clock == "wall" else "cpu"]
            p = max(p, spent / (60.0 * self.minutes))
        return p

    def save(self, final_metrics: dict | None = None) -> None:
        """Write the checkpoint (rank 0 only): weights, optimiser, state, RNG states."""
        if self.rank != 0:
            return
        model, state = self.model, self.state
        save_checkpoint(self.out_path, build_checkpoint(
            "teacher", {**model.config, "type": self.model_type}, self.dataset.scene.to_dict(),
            model.state_dict(), optimizer=self.optimizer.state_dict(), step=state["step"],
            metrics=final_metrics or {"curve": state["curve"]},
            train={"state": state, "options": self.opts, "seed": self.seed},
            rng={"torch": torch.get_rng_state(), "generator": self.gen.get_state()}))

    def periodic_eval(self, log) -> None:
        """PSNR on the periodic views, appended to the curves (rank 0 only)."""
        if not self.periodic_views or self.rank != 0:
            return
        state = self.state
        ev = evaluate(self.model, self.dataset, self.periodic_views, self.eval_stride)
        state["curve"].append([round(state["elapsed"], 2), state["step"], round(ev["psnr"], 3)])
        state["curve_cpu"].append([round(state["cpu"], 2), state["step"], round(ev["psnr"], 3)])
        log(f"step {state['step']:6d}  {state['elapsed']:7.1f} s  test psnr {ev['psnr']:.2f} dB "
            f"(views {self.periodic_views}, stride {self.eval_stride}, {ev['seconds']:.1f} s)")


def _start(dataset, model_type: str, out_path: Path, opts: dict[str, Any], steps, minutes,
           clock: str, seed: int, resume: bool, config: dict[str, Any] | None, rank: int,
           world: int, log) -> _Run:
    """A fresh model and optimiser, or (resume) those of out_path with its state, options and
    RNG states; a budget given with resume replaces the checkpoint's."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed * 1000 + rank)
    state: dict[str, Any] = {"step": 0, "elapsed": 0.0, "cpu": 0.0, "upsampled": 0,
                             "occupancy": 0, "samples_stage": 0, "curve": [], "curve_cpu": [],
                             "steps": steps, "minutes": minutes, "clock": clock}
    ckpt = None
    if resume and out_path.is_file():
        ckpt = load_checkpoint(out_path, kind="teacher")
        if ckpt["model"].get("type") != model_type:
            raise CheckpointError(f"{out_path}: a {ckpt['model'].get('type')!r} teacher, "
                                  f"cannot resume it as {model_type!r}")
        state.update(ckpt.get("train", {}).get("state", {}))
        opts.update(ckpt.get("train", {}).get("options", {}))
        if steps is None and minutes is None:
            steps, minutes = state["steps"], state["minutes"]
        elif (steps, minutes) != (state["steps"], state["minutes"]):
            # A budget given with --resume replaces the checkpoint's (to cut a run short or
            # extend it); the learning-rate schedule follows the new budget from here on.
            log(f"resume: budget {state['steps']} steps / {state['minutes']} min replaced by "
                f"{steps} steps / {minutes} min")
            state["steps"], state["minutes"] = steps, minutes
        clock = state.get("clock", "wall")
        model = build_model(model_type, ckpt["model"], dataset.scene, seed)
        model.load_state_dict(ckpt["state_dict"])
        log(f"resumed {out_path} at step {state['step']} ({state['elapsed']:.0f} s trained)")
    else:
        model = build_model(model_type, config or {}, dataset.scene, seed)
    optimizer = build_optimizer(model, model_type, opts)
    if ckpt is not None:
        if ckpt.get("optimizer"):
            optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("rng"):
            torch.set_rng_state(ckpt["rng"]["torch"])
            gen.set_state(ckpt["rng"]["generator"])
    return _Run(dataset, model_type, out_path, opts, seed, rank, world, model, optimizer, gen,
                state, steps, minutes, clock)


def _train_step(run: _Run, rays_o: Tensor, rays_d: Tensor, colours: Tensor,
                log) -> tuple[float, dict]:
    """One optimiser step on a random batch of train rays, schedule changes first; returns the
    batch's colour MSE and the model's outputs. A non-finite loss raises TeacherTrainingError
    before anything is changed."""
    model, opts, state, gen = run.model, run.opts, run.state, run.gen
    grid = run.model_type == "grid"
    if grid:
        run.optimizer = _grid_schedule(model, run.optimizer, opts, state, run.progress(), log)
    set_lr(run.optimizer, run.progress(), opts["lr_final_ratio"])
    t0, c0 = time.perf_counter(), time.process_time()
    idx = torch.randint(0, rays_o.shape[0], (opts["batch_rays"],), generator=gen)
    target = colours[idx]
    if grid:
        out = model(rays_o[idx], rays_d[idx], stratified=True, generator=gen)
    elif opts["autocast_bf16"]:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model.training_forward(rays_o[idx], rays_d[idx], generator=gen)
    else:
        out = model.training_forward(rays_o[idx], rays_d[idx], generator=gen)
    mse = torch.mean((out["rgb"] - target) ** 2)
    loss = mse
    if "rgb_coarse" in out:
        loss = loss + torch.mean((out["rgb_coarse"] - target) ** 2)
    # The TV prior enters as its closed-form gradient after backward (not through the loss).
    tv_step = grid and bool(opts["tv_density"] or opts["tv_app"]) \
        and state["step"] % opts["tv_every"] == 0
    if grid and opts["distortion"]:
        from nerdf.train.grid_teacher import distortion_loss
        loss = loss + opts["distortion"] * distortion_loss(out["weights"], out["s"])
    if not torch.isfinite(loss):
        raise TeacherTrainingError(
            f"{run.out_path}: non-finite loss ({float(loss.detach())}) at step {state['step']}; "
            f"the last "
            f"good checkpoint (if any) is kept at {run.out_path}")
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if tv_step:
        model.add_tv_grad(opts["tv_every"] * opts["tv_density"],
                          opts["tv_every"] * opts["tv_app"])
    _all_reduce_grads(model, run.world)
    run.optimizer.step()
    state["step"] += 1
    state["elapsed"] += time.perf_counter() - t0
    state["cpu"] += time.process_time() - c0
    return float(mse.detach()), out


def _final_metrics(run: _Run, final: dict[str, Any], test_views: list[int],
                   final_eval_stride: int, wall_seconds: float) -> dict[str, Any]:
    """The metrics file's dict: the final evaluation, the protocol, the curves and the run."""
    state = run.state
    return {
        "model_type": run.model_type,
        "psnr_test": final.get("psnr"),
        "psnr_test_pooled": final.get("psnr_pooled"),
        "psnr_test_per_view": final.get("per_view"),
        "test_views": test_views,
        "clock": run.clock,
        "eval_protocol": (f"final: mean of per-view PSNR over all {len(test_views)} test views at "
                          f"pixel stride {final_eval_stride} (pred clamped to [0,1]); curve: "
                          f"views {run.periodic_views} at stride {run.eval_stride}; seconds = "
                          f"training time excluding evaluation and checkpoint writes"),
        "steps": state["step"],
        "train_seconds": state["elapsed"],
        "train_cpu_seconds": state["cpu"],
        "wall_seconds_this_run": wall_seconds,
        "final_eval_seconds": final.get("seconds"),
        "threads": torch.get_num_threads(),
        "seed": run.seed,
        "config": run.model.config,
        "train_options": run.opts,
        "n_params": run.model.n_params(),
        "curve": state["curve"],
        "curve_cpu": state["curve_cpu"],
    }


def _grid_schedule(model, optimizer, opts: dict[str, Any], state: dict[str, Any],
                   progress: float, log) -> torch.optim.Optimizer:
    """Apply the grid's structure changes that are due; returns the (possibly new) optimiser."""
    ups = opts["upsample_at"]
    rebuilt = False
    while state["upsampled"] < len(ups) and progress >= ups[state["upsampled"]]:
        state["upsampled"] += 1
        res = _grid_res_at(state["upsampled"], model.config, len(ups))
        model.upsample(res)
        rebuilt = True
        log(f"step {state['step']}: grid upsampled to {res}")
    occ = opts["occupancy_at"]
    due = sum(1 for f in occ if progress >= f)
    if due > state["occupancy"] and state["step"] >= opts["occupancy_min_steps"]:
        state["occupancy"] = due          # several updates due at once: one is enough
        frac = model.update_occupancy()
        log(f"step {state['step']}: occupancy updated, {100 * frac:.1f}% of cells occupied")
    sched = opts.get("samples_schedule") or []
    while state["samples_stage"] < len(sched) and progress >= sched[state["samples_stage"]][0]:
        model.set_render_samples(int(sched[state["samples_stage"]][1]))
        state["samples_stage"] += 1
        log(f"step {state['step']}: {model.config['n_samples']} samples per ray")
    if rebuilt:
        return build_optimizer(model, "grid", opts)
    return optimizer
