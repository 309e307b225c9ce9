"""A bounded bank of teacher-rendered rays that the student samples its batches from.

Why: rendering a fresh batch of teacher rays for every student step doubles the step's cost, and
rendering a small set once and replaying it (the old ``--teacher-cache``) lets the student memorise
it (measured: 65k rays replayed ~250 times each cost 1.35 dB). The bank sits between the two: the
teacher keeps adding rays (train/teacher_stream.py renders them in a background thread) and every
ray may be handed out at most ``max_uses`` times, so the student always sees data that is mostly
new while the teacher does only 1 / max_uses of the work of fresh rays.

Storage per ray (M = VDC samples kept per ray):
    rays_o, rays_d   [C, 3]  float32   (exact: the student's encoding is sensitive to the origin)
    rgb              [C, 3]  float16   (colour in [0, 1]: 1e-3 relative precision, below 8-bit)
    s                [C, M]  float16   (sample positions in [0, 1]: spacing <= 4.9e-4)
    density          [C, M]  float16   (teacher density normalised along the ray, in [0, 1]:
                                        the VDC compares normalised densities (distill.vdc_loss), so this is lossless
                                        for it up to the fp16 rounding)
    uses             [C]     int16     (how often the ray was handed out; -1: empty slot)
    serial           [C]     int64     (insertion order, for evicting the oldest first)
    priority         [C]     float32   (the student's last squared error on the ray, for mining)
That is 44 + 4 M bytes a ray: 300 B with M = 64, so 256 MiB hold 0.89 M rays.

Sampling draws ``n`` distinct rays among those with uses < max_uses: uniformly, or with a fraction
``mining`` drawn in proportion to the student's last error on them (hard-ray mining, as R2L and the
NeRDF release oversample the rays the student gets most wrong). Rays never handed out yet get the
largest priority seen, so new data is not starved by mining.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from nerdf.train.compositing import normalise_along_ray

EMPTY = -1


def bytes_per_ray(vdc_samples: int) -> int:
    """Bank storage of one ray (see the module docstring)."""
    return 2 * 3 * 4 + 3 * 2 + 2 * vdc_samples * 2 + 2 + 8 + 4


def capacity_for(megabytes: float, vdc_samples: int) -> int:
    """Rays that fit in ``megabytes`` (MiB) of bank storage."""
    if not megabytes > 0:
        raise ValueError(f"ray bank memory must be > 0 MB, got {megabytes}")
    return max(1, int(megabytes * 2 ** 20 // bytes_per_ray(vdc_samples)))


class RayBank:
    """Teacher rays with a use count each; never hands a ray out more than ``max_uses`` times.

    Args:
        capacity: rays the bank holds (``capacity_for(megabytes, vdc_samples)``).
        vdc_samples: M, the teacher samples kept per ray for the volume density constraint.
        max_uses: the bound on how often one ray is handed out over the run.
    """

    def __init__(self, capacity: int, vdc_samples: int, max_uses: int = 4) -> None:
        if int(capacity) < 1:
            raise ValueError(f"ray bank capacity must be >= 1 ray, got {capacity}")
        if not 1 <= int(max_uses) <= 1000:
            raise ValueError(f"ray bank max_uses must be in 1..1000, got {max_uses}")
        self.capacity, self.vdc_samples, self.max_uses = int(capacity), int(vdc_samples), int(max_uses)
        c, m = self.capacity, self.vdc_samples
        # torch.empty: pages are only touched once a slot is written (see high_water).
        self.rays_o = torch.empty(c, 3)
        self.rays_d = torch.empty(c, 3)
        self.rgb = torch.empty(c, 3, dtype=torch.float16)
        self.s = torch.empty(c, m, dtype=torch.float16)
        self.density = torch.empty(c, m, dtype=torch.float16)
        self.uses = torch.full((c,), EMPTY, dtype=torch.int16)
        self.serial = torch.empty(c, dtype=torch.int64)
        self.priority = torch.empty(c)
        self.high_water = 0        # slots [0, high_water) have held a ray; the rest never did
        self.inserted = 0          # rays ever inserted (the serial counter)
        self.handed_out = 0        # rays ever handed out
        self.evicted_max_uses = 0  # the most uses any evicted ray had had

    # -- filling ---------------------------------------------------------------------------------

    def insert(self, rays_o: Tensor, rays_d: Tensor, rgb: Tensor, s: Tensor, sigma: Tensor) -> Tensor:
        """Add n teacher rays; returns the [n] slots they went to.

        Args:
            rays_o, rays_d, rgb: [n, 3]; s, sigma: [n, M] teacher sample positions and densities
            (sigma is normalised along the ray here).
        Slots are taken in this order: spent rays (handed out max_uses times: they are never used
        again), then never-used storage, then live rays with the most uses, the oldest among
        equals. Reusing spent slots first keeps the touched part of the bank (``high_water``) as
        small as the run needs, so a large memory bound costs nothing until it is used.
        """
        n = rays_o.shape[0]
        if s.shape != (n, self.vdc_samples) or sigma.shape != s.shape:
            raise ValueError(f"ray bank: expected s and sigma of shape {(n, self.vdc_samples)}, "
                             f"got {tuple(s.shape)} and {tuple(sigma.shape)}")
        if n > self.capacity:  # keep the newest rays only
            rays_o, rays_d, rgb, s, sigma = (t[-self.capacity:] for t in (rays_o, rays_d, rgb, s, sigma))
            n = self.capacity
        slots = self._slots_to_fill(n)
        replaced = self.uses[slots]
        if (replaced > EMPTY).any():
            self.evicted_max_uses = max(self.evicted_max_uses, int(replaced.max()))
        self.rays_o[slots] = rays_o.float()
        self.rays_d[slots] = rays_d.float()
        self.rgb[slots] = rgb.to(torch.float16)
        self.s[slots] = s.to(torch.float16)
        self.density[slots] = normalise_along_ray(sigma.float()).to(torch.float16)
        self.uses[slots] = 0
        self.serial[slots] = torch.arange(self.inserted, self.inserted + n)
        self.priority[slots] = float("inf")   # not yet seen by the student: first in line
        self.inserted += n
        self.high_water = max(self.high_water, int(slots.max()) + 1)
        return slots

    def _slots_to_fill(self, n: int) -> Tensor:
        hw = self.high_water
        uses = self.uses[:hw]
        spent = torch.nonzero(uses >= self.max_uses).flatten()
        if spent.numel() >= n:
            return spent[torch.argsort(self.serial[spent])[:n]]
        fresh = torch.arange(hw, min(self.capacity, hw + n - spent.numel()))
        taken = torch.cat([spent, fresh])
        if taken.numel() >= n:
            return taken
        # The bank is full of live rays: overwrite those with the most uses, oldest first
        # (key = uses * 2^40 - serial, largest first).
        key = uses.long() * (1 << 40) - self.serial[:hw]
        key[spent] = torch.iinfo(torch.int64).min   # (fresh slots lie past hw)
        return torch.cat([taken, torch.topk(key, n - taken.numel()).indices])

    # -- sampling --------------------------------------------------------------------------------

    def available(self) -> int:
        """Rays that may still be handed out (uses < max_uses)."""
        return int(self._live().numel())

    def _live(self) -> Tensor:
        uses = self.uses[:self.high_water]
        return torch.nonzero((uses >= 0) & (uses < self.max_uses)).flatten()

    def sample(self, n: int, generator: torch.Generator, mining: float = 0.0) -> Tensor:
        """Pick n distinct available rays (uses < max_uses) and count one use each.

        Args:
            mining: fraction of the n drawn with probability proportional to ``priority`` (the
                student's last error on the ray); the rest uniformly.
        Returns:
            [n] slot indices (for ``batch`` and ``record_errors``).
        Raises:
            ValueError when fewer than n rays are available (the caller refills first).
        """
        live = self._live()
        if live.numel() < n:
            raise ValueError(f"ray bank: {n} rays asked for, only {live.numel()} available")
        n_hard = int(round(n * min(max(mining, 0.0), 1.0)))
        chosen = live[torch.randperm(live.numel(), generator=generator)[:n - n_hard]]
        if n_hard:
            mask = torch.ones(live.numel(), dtype=torch.bool)
            mask[torch.searchsorted(live, chosen)] = False
            rest = live[mask]
            prio = self.priority[rest]
            finite = torch.isfinite(prio)
            top = float(prio[finite].max()) if finite.any() else 1.0
            weights = torch.where(finite, prio, torch.full_like(prio, top)).clamp_min(1e-12)
            picks = torch.multinomial(weights, n_hard, replacement=False, generator=generator)
            chosen = torch.cat([chosen, rest[picks]])
        self.uses[chosen] += 1
        self.handed_out += n
        return chosen

    def batch(self, slots: Tensor) -> dict[str, Tensor]:
        """The rays at ``slots`` as float32 tensors: rays_o, rays_d, rgb [n, 3]; s, sigma [n, M]."""
        return {"rays_o": self.rays_o[slots], "rays_d": self.rays_d[slots],
                "rgb": self.rgb[slots].float(), "s": self.s[slots].float(),
                "sigma": self.density[slots].float()}

    def record_errors(self, slots: Tensor, errors: Tensor) -> None:
        """Store the student's per-ray squared error [n] (mining priority)."""
        self.priority[slots] = errors.detach().float().reshape(-1).cpu()

    # -- bookkeeping -----------------------------------------------------------------------------

    def stats(self) -> dict:
        used = self.uses[:self.high_water]
        used = used[used >= 0]
        return {
            "capacity_rays": self.capacity,
            "megabytes": round(self.capacity * bytes_per_ray(self.vdc_samples) / 2 ** 20, 1),
            "megabytes_touched": round(self.high_water * bytes_per_ray(self.vdc_samples) / 2 ** 20, 1),
            "max_uses": self.max_uses,
            "fresh_rays": self.inserted,
            "rays_handed_out": self.handed_out,
            "reuse_factor": round(self.handed_out / self.inserted, 3) if self.inserted else None,
            "most_uses_of_a_ray": max(self.evicted_max_uses, int(used.max()) if used.numel() else 0),
        }

    def state_dict(self, max_bytes: int = 64 * 2 ** 20) -> dict:
        """Enough to resume exactly: the slot layout (uses and serial of every touched slot) and
        the contents of the rays that can still be handed out.

        Spent rays are never handed out again, so their contents are not kept. When the live
        rays exceed ``max_bytes`` only the counters are kept, and a resumed bank starts empty
        (the run goes on from fresh teacher rays; ``load_state_dict`` returns False).
        """
        hw = self.high_water
        live = self._live()
        counters = {"inserted": self.inserted, "handed_out": self.handed_out,
                    "evicted_max_uses": self.evicted_max_uses}
        if live.numel() * bytes_per_ray(self.vdc_samples) > max_bytes:
            return {"counters": counters, "rays": None}
        rays = {name: getattr(self, name)[live].clone() for name in
                ("rays_o", "rays_d", "rgb", "s", "density", "priority")}
        return {"counters": counters, "live": live.clone(), "rays": rays,
                "uses": self.uses[:hw].clone(), "serial": self.serial[:hw].clone()}

    def load_state_dict(self, state: dict) -> bool:
        """Restore ``state_dict``; returns False when it held no rays (the bank starts empty)."""
        counters = state["counters"]
        self.inserted = int(counters["inserted"])
        self.handed_out = int(counters["handed_out"])
        self.evicted_max_uses = int(counters["evicted_max_uses"])
        self.uses.fill_(EMPTY)
        self.high_water = 0
        if state.get("rays") is None:
            return False
        hw = int(state["uses"].shape[0])
        if hw > self.capacity:
            raise ValueError(f"ray bank state holds {hw} slots; this run's bank has "
                             f"{self.capacity} (resume with the same --bank-mb)")
        if state["rays"]["s"].shape[1:] != self.s.shape[1:]:
            raise ValueError("ray bank state: the VDC sample count differs from this run's")
        self.uses[:hw] = state["uses"]
        self.serial[:hw] = state["serial"]
        live = state["live"]
        for name, value in state["rays"].items():
            getattr(self, name)[live] = value
        self.high_water = hw
        return True


def lockstep_chunk(batch_rays: int, max_uses: int) -> int:
    """Fresh rays to add per step so that uses supplied (chunk x max_uses) meet the batch's."""
    return max(1, math.ceil(batch_rays / max_uses))
