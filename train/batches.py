"""Where each distillation step's batch comes from.

- ``BankedBatches``: teacher rays from the ray bank (train/ray_bank.py), which a background
  thread (train/teacher_stream.py) keeps refilling while the student trains.
- ``PixelBatches``: random pixels of the real training photographs (the optional final fine-tune).

Both hand out float32 tensors on the CPU; the trainer moves them to its device.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from torch import Tensor

from nerdf.runtime.cameras import rays_for_pixels
from nerdf.train.ray_bank import RayBank, bytes_per_ray, capacity_for, lockstep_chunk
from nerdf.train.teacher_stream import TeacherStream, TeacherWorker, teacher_device
from nerdf.train.teacher_training import pixel_rays

if TYPE_CHECKING:  # only for annotations: distill imports this module
    from nerdf.train.distill import DistillConfig


class BankedBatches:
    """Each step's batch, drawn from a ray bank that a background teacher worker keeps refilling.

    lockstep refill (default): every step first adds exactly one chunk of
    ceil(batch / max_uses) fresh teacher rays (waiting for the worker only if it is behind), so the
    uses supplied match the uses taken and the bank's content at step k depends on the seed and k
    alone: the run is deterministic per seed. Before the first step the bank is warmed with
    max_uses batches' worth of rays (a few teacher renders, never a full bank).
    adaptive refill: every chunk the worker has finished goes in, and the student waits only when
    fewer than a batch of rays has uses left: a fast teacher lowers the reuse, a slow one is
    never asked for more than the bound needs. Not deterministic (it depends on timing).
    """

    def __init__(self, teacher, train_cameras: list, rig: str, cfg: DistillConfig, rank: int) -> None:
        if cfg.bank_refill not in ("lockstep", "adaptive"):
            raise ValueError(f"bank_refill must be 'lockstep' or 'adaptive', got {cfg.bank_refill!r}")
        self.cfg = cfg
        chunk = lockstep_chunk(cfg.batch_rays, cfg.bank_max_uses)
        poses = max(1, round(cfg.poses_per_batch * chunk / cfg.batch_rays))
        # The bank stores a fixed number of teacher samples per ray: vdc_samples, or fewer when
        # the teacher renders fewer (a small teacher). One probe ray tells.
        vdc = min(cfg.vdc_samples, teacher_samples(teacher, train_cameras[0]))
        self.stream = TeacherStream(teacher, train_cameras, rig, chunk, poses, vdc,
                                    cfg.ovs, cfg.seed, rank)
        capacity = capacity_for(cfg.bank_mb, vdc)
        warm = chunk * cfg.bank_max_uses ** 2  # = batch * max_uses rays (rounded up to chunks)
        if capacity < warm + chunk:
            raise ValueError(f"--bank-mb {cfg.bank_mb} holds {capacity} rays; this batch and "
                             f"--bank-max-uses need at least {warm + chunk} "
                             f"({(warm + chunk) * bytes_per_ray(vdc) / 2**20:.1f} MB)")
        self.bank = RayBank(capacity, vdc, cfg.bank_max_uses)
        self.warm_chunks = warm // chunk
        self.generator = torch.Generator().manual_seed(cfg.seed * 1000 + rank)
        self.next_chunk = 0          # the stream position the bank has consumed up to
        self.worker: TeacherWorker | None = None

    def start(self) -> None:
        # One torch thread for the teacher unless told: the student keeps the rest of the cores.
        self.worker = TeacherWorker(self.stream, first=self.next_chunk,
                                    threads=self.cfg.teacher_threads or 1)

    def stop(self) -> None:
        if self.worker is not None:
            self.worker.stop()

    def _take_chunk(self, block: bool = True) -> bool:
        item = self.worker.get(block)
        if item is None:
            return False
        self.bank.insert(item.rays_o, item.rays_d, item.rgb, item.s, item.sigma)
        self.next_chunk = item.index + 1
        return True

    def next(self) -> tuple[dict, Tensor]:
        """(the batch as float32 tensors, its bank slots for ``record_errors``)."""
        if self.worker is None:
            self.start()
        n = self.cfg.batch_rays
        while self.next_chunk < self.warm_chunks:
            self._take_chunk()
        if self.cfg.bank_refill == "lockstep":
            self._take_chunk()
        else:
            while self._take_chunk(block=False):
                pass
        while self.bank.available() < n:
            self._take_chunk()
        slots = self.bank.sample(n, self.generator, self.cfg.mining)
        return self.bank.batch(slots), slots

    def stats(self, wall_seconds: float) -> dict:
        stats = self.bank.stats()
        busy = self.worker.busy_seconds if self.worker else 0.0
        stats.update({
            "refill": self.cfg.bank_refill, "mining": self.cfg.mining,
            "teacher_seconds": round(busy, 2),
            "teacher_share_of_wall": round(busy / wall_seconds, 3) if wall_seconds > 0 else None,
            "student_wait_seconds": round(self.worker.wait_seconds if self.worker else 0.0, 2),
        })
        return stats

    def state(self) -> dict:
        return {"generator": self.generator.get_state(), "next_chunk": self.next_chunk,
                "bank": self.bank.state_dict()}

    def load_state(self, state: dict, log: Callable[[str], None]) -> None:
        self.generator.set_state(state["generator"])
        self.next_chunk = int(state.get("next_chunk", 0))
        if "bank" in state and not self.bank.load_state_dict(state["bank"]):
            log("ray bank: the checkpoint kept no rays (too many were live); refilling from the teacher")


def teacher_samples(teacher, camera) -> int:
    """How many samples along a ray the teacher renders (one probe ray through the centre)."""
    o, d = rays_for_pixels(camera, np.array([camera.width / 2]), np.array([camera.height / 2]))
    device = teacher_device(teacher)
    with torch.no_grad():
        out = teacher.render(torch.from_numpy(o).float().to(device),
                             torch.from_numpy(d).float().to(device))
    return int(out.s.shape[1])


class PixelBatches:
    """Random pixels of the real training images (the final fine-tune): colour targets only.

    The teacher's own errors bound what distillation can reach; a short last phase on the
    photographs themselves lets the student correct some of them (no VDC: no teacher densities).
    """

    def __init__(self, cameras: list, images, seed: int, rank: int) -> None:
        self.rays_o, self.rays_d, self.rgb = pixel_rays(cameras, images)
        self.generator = torch.Generator().manual_seed(seed * 1000 + rank + 11)

    def next(self, n: int) -> dict:
        idx = torch.randint(self.rgb.shape[0], (n,), generator=self.generator)
        return {"rays_o": self.rays_o[idx], "rays_d": self.rays_d[idx], "rgb": self.rgb[idx]}

