"""Figures written headless: matplotlib's pyplot on the Agg backend, chosen in one place.

Every command that draws (``drp plot``, ``drp demo``, ``drp visualize``, the loss plot of
``drp pretrain``, the benchmarks' figures) runs without a display; the Agg backend renders to
files only.
"""

from __future__ import annotations

from types import ModuleType


def pyplot() -> ModuleType:
    """``matplotlib.pyplot`` with the Agg backend selected (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
