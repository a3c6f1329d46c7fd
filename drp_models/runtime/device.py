"""Device choice and mixed precision: CUDA when present, else CPU.

bf16 autocast (float32 weights, bf16 compute where autocast allows it) is the default on CUDA.
On CPU it pays only for large matrix products on a CPU with native bf16 (AMX or AVX512-BF16):
:func:`cpu_bf16_supported` says whether this one has it, and callers enable it for the parts
where it pays (``FinetuneConfig.performance.cpu_bf16``, ``.cpu_bf16_world_model``,
``PretrainConfig.performance.cpu_bf16``).

:func:`parse_device` checks the ``--device`` a user gives before anything is built: one-line
errors for a name torch does not know and for a CUDA device on a machine without CUDA (or
without that GPU)."""

from __future__ import annotations

import contextlib
from contextlib import AbstractContextManager

import torch


def default_device() -> torch.device:
    """The device to run on: ``cuda`` if a GPU is available, else ``cpu``."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def autocast(device: torch.device | str, cpu: bool = False, enabled: bool = True
             ) -> AbstractContextManager:
    """bf16 autocast on CUDA; on CPU only with ``cpu=True`` and a CPU with native bf16
    (otherwise a no-op context: emulated bf16 is many times slower than float32).
    ``enabled=False`` (a config's ``amp`` off): a no-op context everywhere."""
    device = torch.device(device)
    if not enabled:
        return contextlib.nullcontext()
    if device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    if cpu and device.type == "cpu" and cpu_bf16_supported():
        return torch.autocast(device_type="cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def no_autocast(device: torch.device | str) -> AbstractContextManager:
    """A region computed in float32 even inside an autocast region."""
    return torch.autocast(device_type=torch.device(device).type, enabled=False)


def compute_dtype(device: torch.device | str, default: torch.dtype) -> torch.dtype:
    """The dtype a product on ``device`` computes in here: the autocast dtype inside an
    autocast region of that device type, else ``default`` (e.g. the weights' dtype). Inputs
    converted to it once are not cast again by the operation."""
    kind = torch.device(device).type
    return torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else default


def computes_in_cpu_bf16(x: torch.Tensor) -> bool:
    """Whether products of ``x`` compute in bf16 on CPU here (under autocast, or bf16 data):
    where the models' CPU-specific layer forms were measured to pay (docs/speed.md)."""
    return x.device.type == "cpu" and compute_dtype(x.device, x.dtype) == torch.bfloat16


def cpu_bf16_supported() -> bool:
    """Whether this CPU computes bf16 natively (AMX tiles or AVX512-BF16)."""
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


def parse_device(name: str | torch.device | None) -> torch.device:
    """``name`` as a torch.device (None: `default_device`); raises ValueError when it does not
    name a device this machine has."""
    if name is None:
        return default_device()
    if isinstance(name, torch.device):
        device = name
    else:
        try:
            device = torch.device(str(name))
        except (RuntimeError, ValueError):
            raise ValueError(f"unknown device {str(name)!r}: expected cpu, cuda, cuda:N, mps, "
                             "...") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {str(name)!r} asked for, but CUDA is not available here "
                             "(use --device cpu, or leave --device out)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {str(name)!r} asked for, but this machine has "
                             f"{torch.cuda.device_count()} CUDA device(s)")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {str(name)!r} asked for, but MPS is not available here")
    return device
