"""Numeric precision of SFMambaNet: float32, or bfloat16 autocast where the hardware multiplies bf16 natively
(CPUs with AVX512-BF16 / AMX, CUDA GPUs with bf16).

`resolve_precision("auto" | "fp32" | "bf16", device, purpose)` -> "fp32" or "bf16"; `autocast(precision, device)`
is the context the network runs in (`sfmcli.model.layers.full_precision` marks what stays float32 inside it).
torch is imported only by the functions, so that the CLI can name the choices without loading it.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

from sfmcli.errors import InputError

if TYPE_CHECKING:
    import torch

PRECISIONS = ("auto", "fp32", "bf16")

# What "auto" means where bf16 is supported, per purpose: bf16 only where it was measured to be as accurate as
# fp32 (docs/history.md, "bf16"): inference missed the kept/dropped agreement bar; training followed fp32 within
# seed noise over 1000 steps (losses within 0.01, validation curves) at 2.26x the steps per second.
AUTO_BF16 = {"inference": False, "train": True}


def bf16_supported(device: torch.device) -> bool:
    """Whether `device` runs bf16 matrix products natively: a CUDA GPU with bf16, or a CPU with AVX512-BF16
    (every CPU with AMX has it too). Elsewhere bf16 is emulated and slower than fp32."""
    import torch

    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return bool(getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)())
    return False


def resolve_precision(precision: str, device: torch.device, purpose: str = "inference") -> str:
    """'auto' -> 'bf16' where AUTO_BF16[purpose] and the device supports it, else 'fp32'; 'bf16' on a device
    without native bf16 is a user error."""
    if precision not in PRECISIONS:
        raise InputError(f"unknown precision {precision!r}; use {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "bf16" if AUTO_BF16[purpose] and bf16_supported(device) else "fp32"
    if precision == "bf16" and not bf16_supported(device):
        raise InputError(f"--precision bf16 needs a CPU with AVX512-BF16 / AMX or a CUDA GPU with bf16; this "
                         f"{device.type} has neither (use fp32 or auto)")
    return precision


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The context to run the network in at a resolved `precision` ('fp32' or 'bf16')."""
    if precision == "bf16":
        import torch

        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


__all__ = ["AUTO_BF16", "PRECISIONS", "autocast", "bf16_supported", "resolve_precision"]
