"""Tiny students with random weights, for tests of export, rendering and the command lines:
the plain student (``TINY`` sizes), one with a frame upsampler, one whose grid is copied from a
grid teacher; a student checkpoint on disk, and an exported NDC student model.

Random init gives nearly flat outputs, so each builder scales the last layer (or the
upsampler's) until colour and density vary: parity checks then compare real signal.
"""

from __future__ import annotations

from pathlib import Path

import torch

from helpers.scene_infos import ndc_scene
from nerdf.export.onnx_export import export_student
from nerdf.runtime.contract import SceneInfo
from nerdf.train.checkpoint import save_checkpoint
from nerdf.train.student import Student, StudentConfig
from nerdf.train.teacher_features import init_from_teacher, vm_config_from_teacher

TINY = dict(depth=2, width=32, n_fourier=4, n_points=4, n_samples=16)
# The frame-upsampler student's sizes: TINY with a short positional encoding and SH degree 2.
SMALL = dict(depth=2, width=32, n_fourier=4, n_points=4, n_samples=16, pe_freqs=4, sh_degrees=2)


def make_student(scene: SceneInfo, head: str = "fourier", seed: int = 0) -> Student:
    torch.manual_seed(seed)
    student = Student(StudentConfig(head=head, **TINY), scene).eval()
    # Random init gives nearly flat outputs; a larger last layer makes colour and density vary.
    with torch.no_grad():
        student.mlp.out.weight.mul_(8.0)
    return student


def frame_student(factor: int, seed: int = 0) -> Student:
    """A SMALL student of the NDC scene with a ``factor``x frame upsampler."""
    torch.manual_seed(seed)
    student = Student(StudentConfig(**SMALL, upsample=factor, upsample_channels=8), ndc_scene())
    torch.nn.init.normal_(student.upsampler.conv3.weight, std=0.05)  # not the bilinear start
    return student.eval()


def vm_student(scene, teacher, seed: int = 0, res_scale: float = 1.0, **override) -> Student:
    """A TINY student whose grid (``--grid vm``) is copied from the grid ``teacher``."""
    torch.manual_seed(seed)
    cfg = StudentConfig(**{**TINY, "grid": "vm", "encoding": "origin,direction",
                           "vm": vm_config_from_teacher(teacher, res_scale, "points"), **override})
    student = Student(cfg, scene)
    init_from_teacher(student.grid, teacher)
    with torch.no_grad():
        student.mlp.out.weight.mul_(8.0)   # outputs that vary (random init is nearly flat)
    return student.eval()


def write_checkpoint(path: Path, student: Student, **override) -> Path:
    """A student checkpoint as nerdf-train writes it; ``override`` replaces payload keys."""
    payload = {"kind": "student", "model": {"type": "student", **student.config.to_dict()},
               "scene": student.scene.to_dict(), "state_dict": student.state_dict(),
               "optimizer": None, "step": 7, "metrics": {}}
    payload.update(override)
    save_checkpoint(path, payload)
    return path


def export_ndc_model(folder: Path) -> Path:
    """``folder``/scene.onnx: the NDC student exported, with a default camera (32x24) and
    training-pose statistics."""
    path = Path(folder) / "scene.onnx"
    export_student(make_student(ndc_scene()), path, bench=False)
    return path
