"""Device choice and mixed precision: CUDA when present, else CPU; bf16 autocast on CUDA only."""

from __future__ import annotations

import contextlib
from contextlib import AbstractContextManager

import torch


def default_device() -> torch.device:
    """The device to run on: ``cuda`` if a GPU is available, else ``cpu``."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def autocast(device: torch.device | str) -> AbstractContextManager:
    """bf16 autocast on CUDA; a no-op context on CPU (fp16/bf16 CPU autocast is slow here)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()
