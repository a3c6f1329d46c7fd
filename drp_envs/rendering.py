"""Headless rendering: the GL backend, chosen before MuJoCo is first imported, and the GL contexts
of environments left open, freed at interpreter exit while the EGL display still exists.

Why the exit needs care. Two libraries render here and both terminate the one EGL display of the
process (the display of the device, shared) in an ``atexit`` hook: dm_control registers its hook
when it is imported (DMC envs), MuJoCo's EGL module when it makes its first context (Meta-World
envs); dm_control also frees each of its contexts in a hook registered when the context is made.
``atexit`` runs the hooks last-registered first, so with a DMC env and a Meta-World env left open
in one process some context was freed after the display was gone, whichever came first, and
``EGL_BAD_DISPLAY`` tracebacks were printed at exit.

So every DRP environment is handed to :func:`close_at_exit` when it is built, and one hook of
this module closes the environments still open at exit. Each call moves that hook to the top of
the ``atexit`` stack, above every hook registered before it, so it runs first. What could still
be registered above it later is MuJoCo's display teardown, made lazily at its first context: a
backend that renders through dm_control calls :func:`renders_through_dm_control` when it starts
to render, which has MuJoCo make its display then and moves the hook above it.
"""

from __future__ import annotations

import atexit
import os
import weakref
from typing import Protocol

from drp_envs.processes import claim_gl


class Closable(Protocol):
    """What the exit hook closes: an object with ``close()``; closing twice is harmless."""

    def close(self) -> None: ...


_open: weakref.WeakSet[Closable] = weakref.WeakSet()  # closed by _close_open at exit
_mujoco_display_made = False


def choose_gl_backend() -> str:
    """Use EGL unless the user chose a MuJoCo GL backend; return the backend in force.

    Without a display dm_control's default (glfw) fails; EGL works headless on CPU (Mesa
    llvmpipe) and on NVIDIA GPUs.
    """
    return os.environ.setdefault("MUJOCO_GL", "egl")


def _close_open() -> None:
    for resource in list(_open):
        resource.close()


def close_at_exit(resource: Closable) -> None:
    """Close ``resource`` at interpreter exit if it is still open, before the GL libraries
    terminate the EGL display (held by a weak reference: it does not keep ``resource`` alive).

    Makes no GL context (an env built only to read its spaces stays fork-safe), and moves this
    module's exit hook above every hook registered so far."""
    _open.add(resource)
    atexit.unregister(_close_open)
    atexit.register(_close_open)


def renders_through_dm_control(resource: Closable) -> None:
    """Call when ``resource`` starts to render through dm_control's GL contexts (before or
    after it makes them): it is closed at exit before the display goes.

    With EGL, MuJoCo's EGL module is first made to create its display (one context made and
    freed, once a process): it registers the display's teardown at its first context, which
    would otherwise come later (a Meta-World env rendering after this one) and run before this
    module's hook. Then :func:`close_at_exit` puts the hook above it."""
    global _mujoco_display_made
    if os.environ.get("MUJOCO_GL", "").lower() == "egl" and not _mujoco_display_made:
        import mujoco

        claim_gl()
        mujoco.GLContext(1, 1).free()
        _mujoco_display_made = True
    close_at_exit(resource)
