"""Shared test setup: headless rendering and deterministic, thread-bounded torch."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")  # tiny models: one thread is fastest

import torch  # noqa: E402

torch.set_num_threads(1)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def small_pretrained(tmp_path_factory):
    """A seeded, untrained small-preset DRP bundle written by save_pretrained (its folder)."""
    from drp_models.config import get_preset
    from drp_models.model import DRPModel
    from drp_models.pretrained import save_pretrained

    torch.manual_seed(0)
    return save_pretrained(DRPModel(get_preset("small")), tmp_path_factory.mktemp("pre") / "small")
