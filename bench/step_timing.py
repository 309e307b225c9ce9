#!/usr/bin/env python
"""Where one distillation step's time goes, and how close it runs to the CPU's GEMM rate.

Replays train/distill.py's step stage by stage with explicit timers (CPU ops are synchronous, so a
perf_counter around each stage is exact):

    rays      OVS poses + random pixels of them (TeacherStream._pose / sample_rays)
    teacher   teacher.render of the batch (no grad), strided to vdc_samples
    encoding  Student.encode (ray space + PE/SH), under autocast like the step
    mlp_fwd   Student.mlp (the GEMMs), under bf16 autocast when bf16
    decode    raw -> coeffs, Fourier decode + compositing (Student.render_coefficients, fp32)
              + the rgb MSE
    vdc       Student.density_at at the teacher's s + vdc_loss + the isfinite check
    bwd_head  backward from the loss to the MLP output (decode, compositing and VDC backward)
    bwd_mlp   backward through the MLP (its GEMMs) into the parameters
    clip      clip_grad_norm_ (the step takes the norm every step)
    optim     zero_grad + Adam.step (the distill.py optimiser: Adam(parameter_groups()))

and also times the unsplit student step exactly as distill.py runs it (``whole_step`` calls
distill.distill_step: model forward, losses, one backward, clip, Adam) to check that splitting
the backward costs nothing.
Every configuration (threads x precision) gets its own student and optimiser and is run in turn
inside each repetition, so all see the same machine load; medians over the repetitions.

FLOPs: the MLP's GEMMs, forward MACs per ray = in*W + (D-1)*W^2 + W*out; forward + backward =
3 x forward MACs x 2 FLOPs (the input layer's data-gradient is not actually computed, so this
slightly over-counts the backward; ``gemm_flops_executed`` leaves it out). Achieved FLOP/s are
given for the whole step (teacher included and excluded) and for the GEMM stages alone
(mlp_fwd + bwd_mlp), against a ceiling measured in the same run: torch.mm of a square W x W
matrix and of the layer's own shape [rays, W] x [W, W], in fp32 and, where torch reports AMX
tiles, bf16.

    python -m nerdf.bench.step_timing --depth 4 --width 256 --threads 1,2 --precision auto
    python -m nerdf.bench.step_timing --teacher runs/teacher.pt --data DATASET_DIR
    python -m nerdf.bench.step_timing --alternatives      # also time Adam/clip/decode variants
    python -m nerdf.bench.step_timing --profile           # plus a torch.autograd.profiler table

Prints one JSON object on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

from nerdf.runtime import cpu
from nerdf.runtime.cli_common import add_threads
from nerdf.train.device import bf16_is_fast
from nerdf.train.distill import DistillConfig, distill_step, vdc_loss
from nerdf.train.student import Student, StudentConfig
from nerdf.train.view_sampling import make_sampler, sample_rays

# What the step uses (batch poses, VDC samples and weight, the clip): distillation's defaults.
DISTILL = DistillConfig()

STAGES = ("rays", "teacher", "encoding", "mlp_fwd", "decode", "vdc", "bwd_head", "bwd_mlp",
          "clip", "optim")
STUDENT_STAGES = STAGES[2:]

# What --variants proposed substitutes (measured by this script: --alternatives times the Adam
# and clip variants): Adam(fused=True) (1.1 ms against 3.0 ms for the default per-parameter loop
# at D4 W256), which distill.py has since adopted, as Student.density_at has the proposed
# compositing.decode_at; clip_foreach saved under 0.1 ms, so the clip is left as it is.
PROPOSED = {"adam": "fused"}


def cpu_info() -> dict:
    """The CPU (runtime/cpu.py: model, the flags that decide the GEMM precision) and torch's view
    of it."""
    return {**cpu.describe(), "logical_cpus": os.cpu_count(),
            "torch_amx": bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()),
            "torch": torch.__version__, "mkldnn": torch.backends.mkldnn.is_available()}


def loadavg() -> list[float] | None:
    try:
        return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


def gemm_ceiling(width: int, rays: int, dtypes: list[torch.dtype], threads: int,
                 repeats: int) -> dict:
    """GFLOP/s of torch.mm, square W x W and the layer shape [rays, W] x [W, W] (median, best)."""
    torch.set_num_threads(threads)
    out = {}
    for dtype in dtypes:
        for label, (m, k, n) in (("square", (width, width, width)), ("layer", (rays, width, width))):
            a = torch.randn(m, k).to(dtype)
            b = torch.randn(k, n).to(dtype)
            flops = 2.0 * m * k * n
            inner = max(1, int(2e8 // flops))  # ~0.2 GFLOP per timing
            for _ in range(3):
                torch.mm(a, b)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                for _ in range(inner):
                    torch.mm(a, b)
                times.append((time.perf_counter() - t0) / inner)
            name = f"{str(dtype).replace('torch.', '')}_{label}"
            out[name] = {"shape": [m, k, n],
                         "gflops_median": round(flops / statistics.median(times) / 1e9, 1),
                         "gflops_best": round(flops / min(times) / 1e9, 1)}
    return out


class Timer:
    def __init__(self) -> None:
        self.t = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + (now - self.t) * 1000.0
        self.t = now


class Config:
    """One (threads, precision) student + optimiser + batch source, seeded identically."""

    def __init__(self, threads: int, bf16: bool, args, teacher, cameras, scene, adam: str,
                 variant: str = "current") -> None:
        self.threads, self.bf16, self.variant = threads, bf16, variant
        self.label = f"t{threads}_{'bf16' if bf16 else 'fp32'}" + (
            "" if variant == "current" else f"_{variant}")
        # "proposed": the changes this benchmark recommends for files it does not own (see
        # PROPOSED), applied here by substitution so both are measured in one run.
        if variant == "proposed":
            adam = PROPOSED["adam"]
        torch.manual_seed(0)
        self.rays = args.rays
        self.student_config = StudentConfig(depth=args.depth, width=args.width, **args.set)
        self.student = Student(self.student_config, scene)
        self.student.train()
        self.optimiser = make_adam(self.student, adam)
        self.sampler = make_sampler(cameras, "forward" if scene.kind == "ndc" else "orbit")
        self.generator = torch.Generator().manual_seed(0)
        self.jitter = torch.Generator().manual_seed(7)
        self.teacher = teacher

    def batch(self, timer: Timer | None) -> dict:
        """distill.py's batch (OVS poses, rays, teacher render, strided to the VDC samples), with
        ray sampling and the teacher's render timed apart."""
        n_poses = max(1, min(DISTILL.poses_per_batch, self.rays))
        counts = [self.rays // n_poses + (i < self.rays % n_poses) for i in range(n_poses)]
        parts = [sample_rays(self.sampler.template, self.sampler.sample(self.generator), n,
                             self.generator) for n in counts]
        rays_o = torch.cat([p[0] for p in parts])
        rays_d = torch.cat([p[1] for p in parts])
        if timer:
            timer.lap("rays")
        with torch.no_grad():
            target = self.teacher.render(rays_o, rays_d)
        stride = max(1, target.s.shape[1] // DISTILL.vdc_samples)
        batch = {"rays_o": rays_o, "rays_d": rays_d, "rgb": target.rgb.float(),
                 "s": target.s[:, ::stride].float(), "sigma": target.sigma_s[:, ::stride].float()}
        if timer:
            timer.lap("teacher")
        return batch

    def staged_step(self, batch: dict, timer: Timer) -> float:
        st, opt = self.student, self.optimiser
        o, d = batch["rays_o"], batch["rays_d"]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            features, _, d_s = st.encode(o, d, jitter=True, generator=self.jitter)
            timer.lap("encoding")
            raw = st.mlp(features)
            timer.lap("mlp_fwd")
            coeffs = raw.float().reshape(raw.shape[0], 4, 2 * st.config.n_fourier)
            with torch.autocast("cpu", enabled=False):
                out = st.render_coefficients(coeffs, o, d, d_s)
        rgb_loss = torch.mean((out["rgb"].float() - batch["rgb"]) ** 2)
        timer.lap("decode")
        sigma = st.density_at(coeffs, batch["s"])
        loss = rgb_loss + DISTILL.vdc_weight * vdc_loss(sigma, batch["sigma"])
        if not torch.isfinite(loss):
            raise RuntimeError("non-finite loss in the benchmark")
        timer.lap("vdc")
        opt.zero_grad(set_to_none=True)
        (g_raw,) = torch.autograd.grad(loss, raw)
        timer.lap("bwd_head")
        raw.backward(g_raw)
        timer.lap("bwd_mlp")
        norm = float(torch.nn.utils.clip_grad_norm_(st.parameters(), DISTILL.grad_clip))
        timer.lap("clip")
        opt.step()
        timer.lap("optim")
        return norm

    def whole_step(self, batch: dict) -> float:
        """distill.py's step (distill.distill_step), unsplit. Returns milliseconds."""
        t0 = time.perf_counter()
        distill_step(self.student, self.student, self.optimiser, batch, DISTILL,
                     jitter=self.jitter, use_bf16=self.bf16)
        return (time.perf_counter() - t0) * 1000.0


def make_adam(student: Student, kind: str) -> torch.optim.Optimizer:
    extra = {"default": {}, "foreach": {"foreach": True}, "fused": {"fused": True},
             "loop": {"foreach": False}}[kind]
    return torch.optim.Adam(student.parameter_groups(), lr=1e-4, **extra)


def gemm_flops(c: StudentConfig, in_dim: int, rays: int) -> tuple[int, int]:
    """(3 x forward MACs x 2, the same without the input layer's data-gradient)."""
    fwd = in_dim * c.width + (c.depth - 1) * c.width * c.width + c.width * c.n_outputs
    return 6 * rays * fwd, 2 * rays * (3 * fwd - in_dim * c.width)


def median(values: list[float]) -> float:
    return round(statistics.median(values), 2)


def alternatives(args, teacher, cameras, scene, threads_list, bf16_list) -> dict:
    """Interleaved timings of candidate replacements for the non-GEMM pieces (same inputs)."""
    res: dict = {}
    for threads in threads_list:
        torch.set_num_threads(threads)
        for bf16 in bf16_list:
            conf = Config(threads, bf16, args, teacher, cameras, scene, "default")
            batch = conf.batch(None)
            st = conf.student
            # Produce gradients once, then time the optimiser and clip variants on them.
            for _ in range(2):
                conf.staged_step(batch, Timer())
            params = list(st.parameters())
            grads = [p.grad.clone() for p in params]
            opts = {k: make_adam(st, k) for k in ("loop", "foreach", "fused")}
            for o in opts.values():  # initialise state
                o.step()
            times: dict[str, list[float]] = {f"adam_{k}": [] for k in opts}
            times.update({"clip_default": [], "clip_foreach": [], "norm_stack": []})
            for _ in range(args.repeats * 3):
                for k, o in opts.items():
                    for p, g in zip(params, grads):
                        p.grad = g.clone()
                    t0 = time.perf_counter()
                    o.step()
                    times[f"adam_{k}"].append((time.perf_counter() - t0) * 1000)
                for p, g in zip(params, grads):
                    p.grad = g.clone()
                t0 = time.perf_counter()
                torch.nn.utils.clip_grad_norm_(params, 1.0)
                times["clip_default"].append((time.perf_counter() - t0) * 1000)
                for p, g in zip(params, grads):
                    p.grad = g.clone()
                t0 = time.perf_counter()
                torch.nn.utils.clip_grad_norm_(params, 1.0, foreach=True)
                times["clip_foreach"].append((time.perf_counter() - t0) * 1000)
                t0 = time.perf_counter()  # distill.py's norm when grad_clip is 0
                float(torch.linalg.vector_norm(torch.stack(
                    [torch.linalg.vector_norm(p.grad) for p in params if p.grad is not None])))
                times["norm_stack"].append((time.perf_counter() - t0) * 1000)
            res[conf.label] = {k: median(v) for k, v in times.items()}
    return res


def profile_table(conf: Config, batch: dict, rows: int) -> str:
    torch.set_num_threads(conf.threads)
    with torch.autograd.profiler.profile() as prof:
        for _ in range(2):
            conf.whole_step(batch)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def parse_list(text: str, cast) -> list:
    return [cast(v) for v in str(text).split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    """The command line: the student's size, the threads and precisions, the teacher, the extras."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--rays", type=int, default=2048)
    p.add_argument("--repeats", type=int, default=5, help="timed repetitions (after 2 warm-up)")
    add_threads(p, "torch threads", many=True)
    p.add_argument("--precision", default="auto",
                   help="fp32 | bf16 | auto (bf16 where AMX, as distill.py) or a comma list")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="another StudentConfig field (repeatable), e.g. --set n_fourier=8")
    p.add_argument("--adam", default="default", choices=("default", "loop", "foreach", "fused"),
                   help="Adam implementation (default: torch's default; distill.py builds fused)")
    p.add_argument("--variants", default="current",
                   help="current | proposed | current,proposed (interleaved): 'proposed' swaps in "
                        "the recommended Adam (PROPOSED in this file)")
    p.add_argument("--teacher", default="builtin:forward",
                   help="builtin:forward | builtin:orbit | a grid/nerf teacher checkpoint")
    p.add_argument("--data", default=None, help="dataset of a --teacher checkpoint (its cameras)")
    p.add_argument("--cache", default=None, help="folder for the generated built-in scene")
    p.add_argument("--alternatives", action="store_true",
                   help="also time Adam loop/foreach/fused and clip variants")
    p.add_argument("--profile", type=int, default=0, metavar="ROWS",
                   help="print a torch.autograd.profiler table of that many rows to stderr")
    return p


def parse_options(p: argparse.ArgumentParser, argv: list[str] | None
                  ) -> tuple[argparse.Namespace, list[int], list[bool]]:
    """(the options, --set made a dict of StudentConfig fields; the thread counts; the
    precisions as bf16 flags, each once)."""
    args = p.parse_args(argv)
    fields = StudentConfig.__dataclass_fields__
    extra = {}
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in fields or key in ("depth", "width"):
            p.error(f"--set {item!r}: not a StudentConfig field (or use --depth/--width)")
        kind = type(fields[key].default)
        extra[key] = kind(value)
    args.set = extra

    threads_list = args.threads or [cpu.physical_cores()]
    bf16_list = []
    for prec in parse_list(args.precision, str):
        if prec not in ("fp32", "bf16", "auto"):
            p.error(f"--precision: fp32, bf16 or auto, got {prec!r}")
        bf16_list.append(bf16_is_fast() if prec == "auto" else prec == "bf16")
    return args, threads_list, list(dict.fromkeys(bf16_list))


def load_teacher_and_cameras(p: argparse.ArgumentParser, args, log) -> tuple:
    """(the teacher, the training cameras rays are drawn from, the scene): the built-in scene's
    analytic field, or a --teacher checkpoint with its --data."""
    if args.teacher.startswith("builtin:"):
        from nerdf.train import builtin

        cache = Path(args.cache) if args.cache else builtin.DEFAULT_CACHE
        dataset, teacher = builtin.load_builtin(args.teacher, cache, log=log)
    else:
        if not args.data:
            p.error("--teacher PATH needs --data DATASET (the cameras to draw rays from)")
        from nerdf.train.datasets import load_dataset
        from nerdf.train.teachers import load_teacher

        teacher = load_teacher(args.teacher)
        dataset = load_dataset(args.data)
    cameras = [dataset.cameras[i] for i in dataset.split["train"]]
    scene = teacher.scene if hasattr(teacher, "scene") else dataset.scene
    return teacher, cameras, scene


def student_flops(conf: Config, rays: int) -> tuple[int, int, int]:
    """(the student's input width, its GEMM FLOPs a step, those actually executed)."""
    from nerdf.train.encoding import encoding_dim

    sc = conf.student_config
    in_dim = (conf.student.in_dim() if hasattr(conf.student, "in_dim") else
              encoding_dim(sc.pe_freqs, sc.sh_degrees, sc.n_points, sc.components))
    return (in_dim, *gemm_flops(sc, in_dim, rays))


def time_configs(configs: list[Config], repeats: int, start: float, log
                 ) -> tuple[dict[str, dict[str, list[float]]], dict[str, list[float]]]:
    """({label: {stage: ms each repetition}}, {label: unsplit step ms each repetition}), the
    configurations interleaved, after 2 warm-up repetitions."""
    laps = {c.label: {s: [] for s in STAGES} for c in configs}
    whole = {c.label: [] for c in configs}
    for rep in range(repeats + 2):
        for conf in configs:
            torch.set_num_threads(conf.threads)
            timer = Timer()
            batch = conf.batch(timer)
            conf.staged_step(batch, timer)
            ms = conf.whole_step(batch)
            if rep >= 2:
                for s in STAGES:
                    laps[conf.label][s].append(timer.laps[s])
                whole[conf.label].append(ms)
        log(f"repetition {rep + 1}/{repeats + 2} ({time.perf_counter() - start:.0f} s)")
    return laps, whole


def config_figures(conf: Config, laps: dict[str, list[float]], whole: list[float], flops: int,
                   args, dtypes: list[torch.dtype]) -> dict:
    """One configuration's figures: median stage times, their shares, achieved GFLOP/s and the
    fraction of the GEMM ceiling measured here for its threads."""
    med = {s: median(v) for s, v in laps.items()}
    student_ms = sum(med[s] for s in STUDENT_STAGES)
    total_ms = student_ms + med["rays"] + med["teacher"]
    gemm_ms = med["mlp_fwd"] + med["bwd_mlp"]
    ceiling = gemm_ceiling(args.width, args.rays, dtypes, conf.threads, max(5, args.repeats))
    prec = "bf16" if conf.bf16 else "fp32"
    # The ceiling is the best timing (what the machine can do; on a machine shared with
    # other jobs the median of a 2-thread mm can fall 10x below it).
    ceil = max(ceiling[f"{'bfloat16' if conf.bf16 else 'float32'}_{k}"]["gflops_best"]
               for k in ("square", "layer"))
    return {
        "threads": conf.threads, "precision": prec, "variant": conf.variant,
        "stages_ms": med,
        "student_step_ms": round(student_ms, 2), "total_ms": round(total_ms, 2),
        "student_step_unsplit_ms": median(whole),
        "share_of_student_step": {s: round(med[s] / student_ms, 3) for s in STUDENT_STAGES},
        "gemm_ms": round(gemm_ms, 2),
        "gflops_step_with_teacher": round(flops / total_ms / 1e6, 1),
        "gflops_student_step": round(flops / student_ms / 1e6, 1),
        "gflops_gemm_stages": round(flops / gemm_ms / 1e6, 1),
        "gemm_ceiling": ceiling,
        "ceiling_gflops": ceil,
        "fraction_of_ceiling": {"student_step": round(flops / student_ms / 1e6 / ceil, 3),
                                "gemm_stages": round(flops / gemm_ms / 1e6 / ceil, 3)},
    }


def main(argv: list[str] | None = None) -> int:
    """Time every configuration and print the report as JSON on stdout; returns 0."""
    p = build_parser()
    args, threads_list, bf16_list = parse_options(p, argv)
    log = lambda m: print(f"[bench_step] {m}", file=sys.stderr, flush=True)
    load_before = loadavg()
    teacher, cameras, scene = load_teacher_and_cameras(p, args, log)

    variants = parse_list(args.variants, str)
    if not set(variants) <= {"current", "proposed"}:
        p.error(f"--variants: current and/or proposed, got {args.variants!r}")
    configs = [Config(t, b, args, teacher, cameras, scene, args.adam, v)
               for t in threads_list for b in bf16_list for v in variants]
    sc = configs[0].student_config
    in_dim, flops, flops_exec = student_flops(configs[0], args.rays)

    start = time.perf_counter()
    laps, whole = time_configs(configs, args.repeats, start, log)
    dtypes = [torch.float32] + ([torch.bfloat16] if any(bf16_list) or cpu_info()["torch_amx"]
                                else [])
    results = {conf.label: config_figures(conf, laps[conf.label], whole[conf.label], flops, args,
                                          dtypes) for conf in configs}
    report = {
        "student": {"depth": args.depth, "width": args.width, "rays": args.rays,
                    "n_fourier": sc.n_fourier, "n_samples": sc.n_samples, "in_dim": in_dim,
                    "params": configs[0].student.n_params()},
        "teacher": args.teacher, "teacher_samples": getattr(teacher, "n_samples", None),
        "adam": args.adam, "repeats": args.repeats,
        "gemm_flops_per_step": flops, "gemm_flops_executed": flops_exec,
        "cpu": cpu_info(), "loadavg_before": load_before, "loadavg_after": loadavg(),
        "wall_seconds": round(time.perf_counter() - start, 1),
        "configs": results,
    }
    if args.alternatives:
        report["alternatives_ms"] = alternatives(args, teacher, cameras, scene, threads_list,
                                                 bf16_list)
    if args.profile:
        batch = configs[-1].batch(None)
        print(profile_table(configs[-1], batch, args.profile), file=sys.stderr)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
