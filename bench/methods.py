"""The sweep's vocabulary, shared by the sweep, its analysis and its report: the methods (a head on
an encoding), the sizes swept, the constants the ratios use, and what a good point is."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from nerdf.train.student import ENCODING_DEFAULTS, GRID_LR_SCALES

PROG = "nerdf-bench"
DEFAULT_SIZE = "504x378"
QUICK_SIZE = "64x48"
RIGHT_SIZE_TOL_DB = 0.5
PAPER_DEFAULT = (8, 384, 12)          # D, W, K of the paper's NeRDF
RATIO_KEYS = ("onnx_vs_torch_eager", "overhead_share", "mlp_vs_gemm_ceiling",
              "nerdf_vs_teacher_speedup", "int8_speedup", "int8_psnr_loss",
              "nerdf_minus_nelf_db_at_equal_fps", "planes_minus_paper_db_at_equal_size",
              "planes_vs_paper_fps_at_equal_size", "edge_fps", "edge_psnr_loss_db")
EDGE_LOSS_DB = 1.0                    # edge_fps: the fastest point within this of D8-W256 fp32
EDGE_REFERENCE = (8, 256)
POINT_KEYS = ("method", "size", "depth", "width", "K", "params", "mb", "flops_per_ray", "psnr",
              "ssim", "fps")


@dataclass(frozen=True)
class GridSpec:
    """A student's learned tri-plane encoding (StudentConfig's grid fields, train/feature_grid.py):
    ``levels`` levels of three [channels, r, r] planes, r = res * 2^level, at ``n_points`` path
    points, fed to the MLP beside the paper's encoding of ``encoding`` only (the points' own
    positional encoding is replaced by the planes, as recommended)."""

    res: int = 64
    levels: int = 2
    channels: int = 8
    combine: str = "sum"
    lr_scale: float = 50.0
    n_points: int = ENCODING_DEFAULTS["planes"]["n_points"]
    encoding: str = ENCODING_DEFAULTS["planes"]["encoding"]

    def student_fields(self) -> dict[str, Any]:
        return {"grid": "planes", "grid_res": self.res, "grid_levels": self.levels,
                "grid_channels": self.channels, "grid_combine": self.combine,
                "grid_lr_scale": self.lr_scale, "n_points": self.n_points,
                "encoding": self.encoding}

    def describe(self) -> str:
        res = "/".join(f"{self.res * 2 ** lv}" for lv in range(self.levels))
        return (f"{self.encoding} + planes ({self.combine}) r {res}, C {self.channels}, "
                f"N {self.n_points}")


GRID_FULL = GridSpec()
GRID_QUICK = GridSpec(res=8, levels=2, channels=4)  # --quick: a few thousand texels


@dataclass(frozen=True)
class VmSpec:
    """The grid teacher's own factorised tables as a student's features (``--grid vm``,
    train/teacher_features.py): density read at every path point (integrated over a segment
    of depth on forward-facing captures), appearance and the teacher's colour head at the points
    of largest weight, the tables frozen; ``vm`` and ``n_points`` are
    ``default_vm_student``'s for the capture. Only a sweep distilled from a grid teacher
    has it; on real captures these students are the accurate ones (BENCHMARKS.md, issue 21)."""

    vm: dict
    n_points: int = ENCODING_DEFAULTS["vm"]["n_points"]
    encoding: str = ENCODING_DEFAULTS["vm"]["encoding"]

    def student_fields(self) -> dict[str, Any]:
        return {"grid": "vm", "vm": self.vm, "grid_lr_scale": GRID_LR_SCALES["vm"],
                "n_points": self.n_points, "encoding": self.encoding}

    def describe(self) -> str:
        res = "x".join(str(r) for r in self.vm["res"])
        density = "integrated over N slabs" if self.vm.get("density_integral") else "N points"
        return (f"{self.encoding} + the teacher's VM tables ({res}), density {density}, "
                f"N {self.n_points}")


@dataclass(frozen=True)
class Method:
    """One curve of the sweep: a student head on an encoding.

    name: the label in bench.json, the table and the chart; head: StudentConfig.head ("fourier":
    the distribution head, "rgb": the NeLF light field); grid: None for the paper's encoding, else
    the tri-plane features; baseline: the method with the same head on the paper's encoding (the
    equal-size comparison), None for the paper's methods themselves."""

    name: str
    head: str
    grid: GridSpec | VmSpec | None = None
    baseline: str | None = None

    @property
    def uses_k(self) -> bool:
        return self.head == "fourier"

    def config(self, depth: int, width: int, k: int | None = None):
        from nerdf.train.student import StudentConfig

        fields: dict[str, Any] = {"head": self.head, "depth": depth, "width": width}
        if self.uses_k and k is not None:
            fields["n_fourier"] = k
        if self.grid is not None:
            fields.update(self.grid.student_fields())
        return StudentConfig(**fields)

    def label(self, cfg) -> str:
        return size_label(cfg.depth, cfg.width, cfg.n_fourier if self.uses_k else None)

    def stem(self, cfg) -> str:
        """File stem of the student's checkpoint and graph (nerdf_D4-W256-K8, nerdf_planes_...)."""
        return f"{self.name.lower().replace('+', '_')}_{self.label(cfg)}"

    def encoding(self, cfg) -> str:
        if self.grid is None:
            return f"{cfg.encoding}, N {cfg.n_points} (paper)"
        return self.grid.describe()


NERDF = Method("NeRDF", "fourier")
NELF = Method("NeLF", "rgb")
PAPER_METHODS = (NERDF, NELF)
NERDF_PLANES_NAME, NELF_PLANES_NAME = "NeRDF+planes", "NeLF+planes"
NERDF_VM_NAME, NELF_VM_NAME = "NeRDF+vm", "NeLF+vm"


def planes_methods(grid: GridSpec = GRID_FULL) -> tuple[Method, Method]:
    """NeRDF and NeLF on the tri-plane encoding ``grid``."""
    return (Method(NERDF_PLANES_NAME, "fourier", grid, baseline=NERDF.name),
            Method(NELF_PLANES_NAME, "rgb", grid, baseline=NELF.name))


@dataclass
class SweepSettings:
    """Every option of a sweep, resolved (bench.cli.settings_from_args; full or --quick)."""

    quick: bool
    planes: bool                   # also the tri-plane students (not --no-planes)
    size: tuple[int, int]          # FPS frame WxH
    depths: list[int]
    widths: list[int]
    ks: list[int]
    steps: int | None
    minutes: float | None
    batch: int
    teacher_size: tuple[int, int]  # NeRF teacher depth x width
    fps_frames: int
    repeats: int
    scene_views: int
    scene_size: tuple[int, int]
    gemm_rows: int
    bank_max_uses: int
    ablation_size: tuple[int, int]
    teacher_steps: int | None = None
    teacher_minutes: float | None = None
    seed: int = 0
    threads: int | None = None
    upsample: tuple[int, ...] = (2, 4)   # frame models of the right-sized NeRDF (() for none)
    upsampler_steps: int = 300
    upsampler_frames: int = 12
    vm: bool = True                      # with a grid teacher, also its tables (not --no-vm)
    nerf_teacher: bool = True            # train / bench a NeRF teacher (not --no-nerf-teacher)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples as lists), as bench.json records it."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def vm_methods(vm: VmSpec) -> tuple[Method, Method]:
    """NeRDF and NeLF on the teacher's own tables ``vm`` (no baseline: the planes-against-paper
    comparison is about learned planes)."""
    return (Method(NERDF_VM_NAME, "fourier", vm), Method(NELF_VM_NAME, "rgb", vm))


def sweep_methods(settings: SweepSettings, vm: VmSpec | None = None) -> list[Method]:
    """The methods of the speed sweep: the paper's two, then (unless --no-planes) the planes,
    then, when distilling from a grid teacher (``vm``) and not --no-vm, its tables."""
    methods = list(PAPER_METHODS)
    if settings.planes:
        methods += planes_methods(GRID_QUICK if settings.quick else GRID_FULL)
    if vm is not None and settings.vm:
        methods += vm_methods(vm)
    return methods


def sweep_configs(settings: SweepSettings, vm: VmSpec | None = None) -> list[tuple[Method, Any]]:
    """(method, StudentConfig) of every student of the sweep: each method at every depth x width
    (x K for the fourier head), in method order."""
    return [(m, m.config(d, w, k)) for m in sweep_methods(settings, vm)
            for d in settings.depths for w in settings.widths
            for k in (settings.ks if m.uses_k else [None])]


def size_label(depth: int, width: int, k: int | None = None) -> str:
    return f"D{depth}-W{width}" + (f"-K{k}" if k else "")


class BenchError(ValueError):
    """Bad arguments or inputs to nerdf-bench; the message names the option or file."""


def is_ok(row: dict) -> bool:
    """A point that was measured: status ok and finite PSNR and FPS."""
    return row.get("status") == "ok" and all(
        isinstance(row.get(k), (int, float)) and math.isfinite(row[k]) for k in ("psnr", "fps"))
