"""``nerdf-train student --size auto``: model no more than the scene needs.

The search itself (the ladder of sizes, when to stop growing, the encoding ladder) is pure logic
in ``train/size_search.py``. This module runs it: each candidate is distilled for a short run,
exported to ONNX and timed through the runtime exactly as it will be deployed. That composes
training, export and the runtime, so it lives in the app wing, which imports all three directly.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path


def choose_size(args, teacher, train_cams, test_cams, test_images, scene, base_cfg):
    """Run the size search over the ladder of ``args`` -> (chosen StudentConfig, record).

    ``args`` are nerdf-train student's options (``--size-ladder``, ``--max-loss``,
    ``--target-psnr``, ``--target-fps``, ``--patience``, ``--search-steps``,
    ``--search-encoding``, the distillation options of the short runs); ``base_cfg`` is the
    student configuration the candidates vary in depth, width, K and samples.
    """
    from nerdf.train import size_search as ss
    from nerdf.train.student import ENCODING_DEFAULTS, Student

    ladder = ss.parse_ladder(args.size_ladder) if args.size_ladder else \
        [ss.Candidate(*c) for c in ss.DEFAULT_LADDER]
    if args.search_steps < 1:
        raise ValueError("--search-steps must be >= 1")
    search = ss.SizeSearch(ladder, args.max_loss, args.target_psnr, args.target_fps,
                           patience=args.patience)
    log = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr))

    def config(c: ss.Candidate):
        return dataclasses.replace(base_cfg, depth=c.depth, width=c.width, n_fourier=c.n_fourier,
                                   n_samples=c.n_samples)

    def flops(c: ss.Candidate) -> int:
        return Student(config(c), scene).flops_per_ray()

    fps_cam = test_cams[0]
    cache: dict = {}

    def time_fps(c: ss.Candidate) -> float:
        if c not in cache:
            cache[c] = graph_fps(Student(config(c), scene).eval(), fps_cam, args.threads)
        return cache[c]

    with tempfile.TemporaryDirectory(prefix="nerdf_size_") as tmp:
        def short_run_cfg(cfg, label):
            return _short_run(args, teacher, train_cams, test_cams, test_images, scene, cfg,
                              Path(tmp) / f"{label}.pt")

        chosen = search.run(flops, time_fps, lambda c: short_run_cfg(config(c), c.label), log,
                            model_bytes=lambda c: 4 * Student(config(c), scene).n_params())
        chosen_cfg = config(chosen)
        if args.search_encoding:
            chosen_cfg, record_enc = _search_encoding(chosen_cfg, search, chosen, scene,
                                                      short_run_cfg, log)
    record = search.record()
    if args.search_encoding:
        record["encoding_search"] = record_enc
    # The reference is the paper's model as published: its size and its encoding (16 path points
    # with positional encoding, no planes), whatever encoding the search itself used.
    paper = ss.Candidate(*ss.PAPER_DEFAULT)
    paper_student = Student(dataclasses.replace(config(paper), grid="none",
                                                **ENCODING_DEFAULTS["none"]), scene)
    paper_flops = paper_student.flops_per_ray()
    record["paper_default"] = {"size": paper.label, "encoding": "paper",
                               "flops_per_ray": paper_flops,
                               "fps": graph_fps(paper_student.eval(), fps_cam, args.threads)}
    chosen_flops = Student(chosen_cfg, scene).flops_per_ray()
    record["chosen_flops_per_ray"] = chosen_flops
    record["chosen_model_bytes"] = 4 * Student(chosen_cfg, scene).n_params()
    record["chosen_fps"] = (time_fps(chosen) if chosen_cfg == config(chosen) else
                            graph_fps(Student(chosen_cfg, scene).eval(), fps_cam, args.threads))
    record["flops_saving_vs_paper_default"] = paper_flops / chosen_flops
    record["fps_frame"] = f"{fps_cam.width}x{fps_cam.height}"
    log(f"size search: chosen {chosen.label} ({search.reason}); "
        f"{record['flops_saving_vs_paper_default']:.1f}x fewer FLOPs than {paper.label}")
    return chosen_cfg, record


def _short_run(args, teacher, train_cams, test_cams, test_images, scene, cfg, path):
    """One short distillation of the size search -> (held-out PSNR, steps, seconds)."""
    from nerdf.train.distill import DistillConfig, HeldOut, distill

    dcfg = DistillConfig(steps=args.search_steps, batch_rays=args.batch, lr=args.lr,
                         warmup_steps=max(1, min(100, args.search_steps // 10)),
                         vdc_weight=0.0 if args.no_vdc else args.vdc_weight, ovs=not args.no_ovs,
                         bf16=False if args.fp32 else (True if args.bf16 else None),
                         eval_every=0, checkpoint_every=0, seed=args.seed, score_teacher=False)
    metrics, _ = distill(teacher, train_cams, HeldOut(test_cams, test_images), scene, cfg, dcfg,
                         path, log=lambda m: None)
    return float(metrics["held_out"]["psnr"]), int(metrics["steps"]), float(metrics["wall_seconds"])


def _search_encoding(cfg, search, chosen, scene, short_run_cfg, log):
    """--search-encoding: at the chosen size, fewer path points and octaves where they cost less
    than --max-loss; returns (config, record)."""
    from nerdf.train import size_search as ss
    from nerdf.train.student import Student

    own = next(t for t in search.trials if t.candidate == chosen and t.psnr is not None)
    trials = []
    for enc in ss.encoding_ladder(cfg.n_points, cfg.pe_freqs):
        c = with_encoding(cfg, enc)
        trial = {"encoding": enc, "label": enc.label,
                 "flops_per_ray": int(Student(c, scene).flops_per_ray()),
                 "in_dim": int(Student(c, scene).in_dim())}
        if not trials:   # the size's own encoding: its size-search run
            trial.update(psnr=own.psnr, steps=own.steps, seconds=own.seconds)
        else:
            trial["psnr"], trial["steps"], trial["seconds"] = short_run_cfg(c, f"enc_{enc.label}")
        log(f"encoding search: {enc.label} ({trial['in_dim']} inputs, "
            f"{trial['flops_per_ray'] / 1e6:.2f} MFLOP/ray) {trial['psnr']:.2f} dB")
        trials.append(trial)
    pick = ss.choose_encoding(trials, search.max_loss)
    enc = pick["encoding"]
    record = {"chosen": enc.label, "rule": f"cheapest within --max-loss {search.max_loss:g} dB "
              f"of {trials[0]['label']}", "trials": [{k: v for k, v in t.items() if k != "encoding"}
                                                     for t in trials]}
    log(f"encoding search: chosen {enc.label}")
    return with_encoding(cfg, enc), record


def with_encoding(cfg, enc):
    """``cfg`` with the encoding ``enc``'s path points and octaves; a vm student's density
    integral (one segment a path point) follows its path points."""
    vm = cfg.vm
    if vm and vm.get("density_integral") is not None:
        vm = {**vm, "density_integral": int(enc.n_points)}
    return dataclasses.replace(cfg, n_points=enc.n_points, pe_freqs=enc.pe_freqs, vm=vm)


def graph_fps(student, cam, threads: int | None) -> float:
    """Frames per second of ``student`` as deployed, on one frame of ``cam`` (best of 2): exported
    to ONNX (no timing of its own) and rendered through the runtime."""
    from nerdf.export.onnx_export import export_student
    from nerdf.runtime.model import NerdfModel
    from nerdf.runtime.timing import best_of

    with tempfile.TemporaryDirectory(prefix="nerdf_fps_") as tmp:
        path = Path(tmp) / "candidate.onnx"
        try:
            export_student(student, path, bench=False)
        except Exception as err:   # one line for the command's error, naming the stage
            raise RuntimeError(f"size search: exporting a candidate failed: {err}") from err
        model = NerdfModel.open(path, "cpu", threads)
        return 1.0 / best_of(lambda: model.render_camera(cam), repeats=2)
