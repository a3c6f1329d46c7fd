"""Device choice and mixed precision: CUDA when present, else CPU.

bf16 autocast (float32 weights, bf16 compute where autocast allows it) is the default on CUDA.
On CPU it pays only for large matrix products on a CPU with native bf16 (AMX or AVX512-BF16):
:func:`cpu_bf16_supported` says whether this one has it, and callers enable it for the parts
where it was measured to pay (see docs/speed.md)."""

from __future__ import annotations

import contextlib
from contextlib import AbstractContextManager

import torch


def default_device() -> torch.device:
    """The device to run on: ``cuda`` if a GPU is available, else ``cpu``."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def autocast(device: torch.device | str, cpu: bool = False) -> AbstractContextManager:
    """bf16 autocast on CUDA; on CPU only with ``cpu=True`` and a CPU with native bf16
    (otherwise a no-op context: emulated bf16 is many times slower than float32)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    if cpu and device.type == "cpu" and cpu_bf16_supported():
        return torch.autocast(device_type="cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def no_autocast(device: torch.device | str) -> AbstractContextManager:
    """A region computed in float32 even inside an autocast region."""
    return torch.autocast(device_type=torch.device(device).type, enabled=False)


def cpu_bf16_supported() -> bool:
    """Whether this CPU computes bf16 natively (AMX tiles or AVX512-BF16)."""
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)
