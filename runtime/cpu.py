"""What this CPU is and which of its instructions decide nerdf's speed (Linux /proc/cpuinfo).

    cpu_model()       -> "Intel(R) Xeon(R) Platinum 8480+"
    cpu_flags()       -> {"amx": True, "avx512_vnni": True, "avx_vnni": False, "avx512_bf16": True, ...}
    physical_cores()  -> 2      (what the render and serve commands use by default)

Integer matrix products are fast on a CPU with VNNI (avx512_vnni / avx_vnni) or AMX (amx_int8)
and no faster than float32 on one with neither, so the precision a model was exported in is only
right for CPUs like the one it was measured on: ``missing_for`` says what a new CPU lacks.
"""

from __future__ import annotations

import os
import platform
from functools import lru_cache
from pathlib import Path

# The flags recorded beside every figure and in exported models. "amx" stands for amx_int8 and
# amx_tile together (what onnxruntime's int8 kernels use); the others are /proc/cpuinfo names.
FLAGS = ("amx", "amx_bf16", "avx512_vnni", "avx_vnni", "avx512_bf16", "avx512f", "avx2", "fma")
# Flags an int8 choice measured fast relies on: any one of them makes integer GEMMs fast.
INT8_FAST = ("amx", "avx512_vnni", "avx_vnni")

_CPUINFO = Path("/proc/cpuinfo")


def _cpuinfo_fields(text: str) -> tuple[str, set[str], set[tuple[str, str]]]:
    """(model name, flags of the first processor, {(physical id, core id)}) from cpuinfo text."""
    model, flags, cores = "", set(), set()
    physical = core = ""
    for line in text.splitlines() + [""]:
        key, _, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if key == "model name" and not model:
            model = value
        elif key == "flags" and not flags:
            flags = set(value.split())
        elif key == "physical id":
            physical = value
        elif key == "core id":
            core = value
        elif not line.strip():  # a blank line ends one processor's block
            if core:
                cores.add((physical, core))
            physical = core = ""
    return model, flags, cores


@lru_cache(maxsize=1)
def _read() -> tuple[str, frozenset[str], int]:
    try:
        model, flags, cores = _cpuinfo_fields(_CPUINFO.read_text(errors="replace"))
    except OSError:  # not Linux, or /proc not mounted (some sandboxes)
        model, flags, cores = "", set(), set()
    return model or platform.processor() or "unknown", frozenset(flags), len(cores)


def cpu_model() -> str:
    """The CPU's model name ("unknown" where the system does not say)."""
    return _read()[0]


def flags_from_names(names: set[str] | frozenset[str]) -> dict[str, bool]:
    """Our FLAGS as booleans from a set of /proc/cpuinfo flag names."""
    out = {}
    for flag in FLAGS:
        out[flag] = ({"amx_tile", "amx_int8"} <= names) if flag == "amx" else flag in names
    return out


def cpu_flags() -> dict[str, bool]:
    """{flag: present} for every name in FLAGS, on this CPU."""
    return flags_from_names(_read()[1])


def usable_cpus() -> int:
    """Logical CPUs this process may run on (its affinity mask, e.g. a container's --cpus)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def physical_cores() -> int:
    """Physical cores this process can use: hyper-threads share one core's matrix units, so a
    second thread per core only adds contention. Bounded by the affinity mask."""
    cores = _read()[2]
    usable = usable_cpus()
    if cores <= 0:
        return usable
    logical = os.cpu_count() or usable
    per_core = max(1, logical // cores)
    return max(1, min(cores, usable // per_core if usable >= per_core else 1))


def describe() -> dict:
    """The machine record benchmarks and exports keep beside their figures."""
    return {"cpu_model": cpu_model(), "cpu_flags": cpu_flags(), "physical_cores": physical_cores(),
            "usable_cpus": usable_cpus()}


def missing_for(recorded_flags: dict, needed: tuple[str, ...] = INT8_FAST) -> list[str]:
    """The flags of ``needed`` that the recording CPU had and this one lacks, when this CPU has
    none of them at all (one of VNNI / AMX is enough for fast integer products)."""
    here = cpu_flags()
    if any(here.get(f) for f in needed):
        return []
    return [f for f in needed if recorded_flags.get(f)]
