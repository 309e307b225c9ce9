"""A tiny grid teacher (``TINY_GRID``) whose tables look trained, for the tests that copy a
teacher's grid into a student (``--grid vm``) and for the edge bench's teacher."""

from __future__ import annotations

import torch

from nerdf.train.grid_teacher import GridTeacher

TINY_GRID = {"res_init": [12, 10, 8], "res_final": [12, 10, 8], "n_density": [4, 2, 2],
             "n_app": [6, 3, 3], "app_dim": 9, "mlp_width": 16, "n_samples": 32,
             "occ_res": [8, 8, 8]}


def textured_teacher(scene, seed: int = 0) -> GridTeacher:
    """A tiny grid teacher with tables far from their init (as a trained one is)."""
    teacher = GridTeacher(TINY_GRID, scene, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in teacher.grid_parameters():
            p.add_(torch.randn(p.shape, generator=gen))
    return teacher.eval()
