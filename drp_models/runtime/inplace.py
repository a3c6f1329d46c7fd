"""ELU activations computed in place, for training processes.

An ``nn.ELU`` inside an ``nn.Sequential`` reads a tensor that nothing else reads: the output
of the layer before it (a convolution, a linear map or a LayerNorm, none of whose backward
passes needs its own output). The modules that call such an ELU themselves (``ConvEncoder``,
``ConvDecoder`` and ``ContextDecoder`` index into their ``Sequential``; ``RSSM.observe`` runs
the layers after the first of its dense blocks) pass it a fresh tensor too, and a new caller
must: an input read again after the ELU would read its output
(tests/test_inplace_activations.py compares the losses and gradients). Computed in place,
the ELU writes over that tensor instead of allocating another of its size, and its backward
pass takes the derivative from the output, exp(x) = ELU(x) + 1 for x <= 0, instead of keeping
the input as well: one activation kept for backward in place of two, and a backward kernel
that computes no exponential.

The function is the same. In float32 the gradients agree to rounding; under bf16 autocast the
output the derivative is read from is rounded to bf16, which moves the gradients by a small
fraction of what bf16 itself moves them (tests/test_inplace_activations.py holds both;
docs/speed.md has the figures).
"""

from __future__ import annotations

from torch import nn


def inplace_activations(module: nn.Module, enabled: bool = True) -> int:
    """Make every ``nn.ELU`` that is a direct child of an ``nn.Sequential`` in ``module``
    compute in place (``enabled``) or not; returns how many were set. ELUs elsewhere (called
    by a module's own forward, whose input it may read again) are left as they are."""
    count = 0
    for parent in module.modules():
        if not isinstance(parent, nn.Sequential):
            continue
        for child in parent.children():
            if isinstance(child, nn.ELU):
                child.inplace = bool(enabled)
                count += 1
    return count
