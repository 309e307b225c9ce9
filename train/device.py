"""Where training runs: CUDA when a GPU is present, else the CPU; and which reduced precision.

    pick_device("auto")        -> cuda if torch.cuda.is_available() else cpu
    mixed_precision(device, b) -> whether to run the student's MLP under bf16 torch.autocast

bf16 autocast helps the CPU only with AMX tiles (measured: ~2x with AMX, 2.5x slower without, see
``bf16_is_fast``); on a GPU it is used where the device supports bf16. TF32 matrix products are
switched on for CUDA: the student's colours are 8-bit targets, far coarser than TF32's 10-bit
mantissa error on a sum of products.
"""

from __future__ import annotations

import torch


def bf16_is_fast() -> bool:
    """Whether bf16 autocast speeds the CPU student step up: only with AMX tiles.

    Measured with nerdf.bench.step_timing (D=8, W=384): on a CPU with AMX the bf16 step was 1.97x
    the fp32 one at equal accuracy; on an AVX-512 Xeon without AMX or VNNI it was 2.5x slower
    (1127 vs 455 ms), because autocast then only adds conversions.
    """
    return bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)())


def pick_device(request: str = "auto") -> torch.device:
    """'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:N'; a GPU asked for but absent is an
    error naming the flag, never a silent fallback."""
    if request == "auto":
        request = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(request)
    except RuntimeError:
        raise ValueError(f"--device must be auto, cpu or cuda[:N], got {request!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {request}: torch sees no CUDA GPU on this machine")
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    elif device.type != "cpu":
        raise ValueError(f"--device must be auto, cpu or cuda[:N], got {request!r}")
    return device


def mixed_precision(device: torch.device, bf16: bool | None) -> bool:
    """Whether to run the MLP under bf16 autocast: the request, or (None) where it is fast."""
    if bf16 is not None:
        return bool(bf16)
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return bf16_is_fast()
