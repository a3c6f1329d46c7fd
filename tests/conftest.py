"""Shared test setup: headless rendering and deterministic, thread-bounded torch."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "2")
