"""Headless rendering backend selection: must run before MuJoCo is first imported."""

import os


def choose_gl_backend() -> str:
    """Use EGL unless the user chose a MuJoCo GL backend; return the backend in force.

    Without a display dm_control's default (glfw) fails; EGL works headless on CPU (Mesa
    llvmpipe) and on NVIDIA GPUs.
    """
    return os.environ.setdefault("MUJOCO_GL", "egl")
