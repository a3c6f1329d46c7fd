"""Environments inside worker processes: a worker whose parent is gone ends itself, and a
process forked from one that rendered refuses to render instead of hanging."""

from __future__ import annotations

import multiprocessing
import os
import threading
import time

_watched_in: int | None = None  # the pid of the process whose parent is being watched
_gl_pid: int | None = None  # the pid of the process that made this interpreter's GL contexts


def claim_gl() -> None:
    """Call before making or using a GL render context.

    EGL and OSMesa keep driver threads and state that a ``fork`` does not carry over: a child
    forked after its parent rendered blocks forever at its first render. Module state is copied
    by the fork, so such a child sees its parent's pid here and gets a clear error instead.
    """
    global _gl_pid
    pid = os.getpid()
    if _gl_pid is not None and _gl_pid != pid:
        raise RuntimeError(
            "this process was forked from one that had already rendered with OpenGL, and "
            "would hang at its first render: start worker processes with the 'spawn' method "
            "(gym.make_vec(..., vectorization_mode='async', vector_kwargs={'context': "
            "'spawn'})), or fork before rendering anything")
    _gl_pid = pid


def exit_with_parent(poll_seconds: float = 0.5) -> None:
    """In a ``multiprocessing`` child, end this process soon after its parent dies.

    Gymnasium's async vector env runs each env in a worker that waits on a pipe to its parent;
    with the default ``fork`` context a later worker inherits the pipes of the earlier ones, so
    a parent killed with SIGKILL leaves workers that never see their pipe close. A daemon
    thread notices the re-parenting instead (``os.getppid()`` changes) and exits the process
    at once. Does nothing outside a ``multiprocessing`` child, and starts one thread a process.
    """
    global _watched_in
    if multiprocessing.parent_process() is None or _watched_in == os.getpid():
        return
    _watched_in = os.getpid()
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(poll_seconds)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="drp-exit-with-parent", daemon=True).start()
