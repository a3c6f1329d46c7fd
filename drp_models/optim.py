"""The Adam optimizer every part of the project trains with (Table 5: Adam; IPV: eps 1e-5)."""

from __future__ import annotations

from collections.abc import Iterable

import torch


def adam(params: Iterable[torch.nn.Parameter], lr: float, eps: float = 1e-5,
         fused: bool = True) -> torch.optim.Adam:
    """Adam; ``fused=True`` uses PyTorch's fused kernel (the same update in one pass over the
    parameters: faster a step on CPU, docs/speed.md) where this PyTorch has it for the device."""
    params = list(params)
    if fused and params:
        try:
            return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
        except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device / dtype
            pass
    return torch.optim.Adam(params, lr=lr, eps=eps)
