"""Shared test setup: headless rendering and deterministic, thread-bounded torch."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")  # tiny models: one thread is fastest

import torch  # noqa: E402

torch.set_num_threads(1)
