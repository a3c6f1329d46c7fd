"""The ``--device`` a user gives, checked before anything is built: one-line errors for a name
torch does not know and for a CUDA device on a machine without CUDA (or without that GPU)."""

from __future__ import annotations

import torch

from drp_models.device import default_device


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
