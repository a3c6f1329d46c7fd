"""SIGINT and SIGTERM end a training run cleanly: the step in progress finishes, the loop saves a
checkpoint, and the run stops with `RunInterrupted`.

`stop_on_signals` wraps a training function. While it runs, the first SIGINT (Ctrl-C) or SIGTERM
(``kill``, a scheduler's preemption) only records the request; the training loop reads it with
`stop_requested` once per step, leaves the loop and saves as it does at the end of a run. When the
function has returned, `RunInterrupted` (a ``KeyboardInterrupt``) is raised, so a script stops as
it would on Ctrl-C, and ``drp`` commands report it on one line and exit with 128 + the signal
number. A second signal stops at once, without saving (``KeyboardInterrupt``).

Handlers are installed only in the main thread (Python delivers signals there), only by the
outermost wrapped call, and not for a signal the process ignores (``nohup``, a background job of
a script); the previous handlers come back when it returns.
"""

from __future__ import annotations

import functools
import signal
import threading
from collections.abc import Callable
from typing import Any, TypeVar

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
F = TypeVar("F", bound=Callable[..., Any])


class RunInterrupted(KeyboardInterrupt):
    """A run stopped on SIGINT / SIGTERM after saving its checkpoint."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.signal_name = signal.Signals(signum).name
        super().__init__(f"stopped by {self.signal_name} after saving a checkpoint; run the same "
                         "command again to resume")

    @property
    def exit_code(self) -> int:
        """The shell's code for a process ended by this signal (130 for SIGINT, 143 SIGTERM)."""
        return 128 + self.signum


class _State:
    depth = 0
    signum: int | None = None
    previous: dict[int, Any] = {}


def stop_requested() -> int | None:
    """The signal number of a stop request received inside `stop_on_signals`, else None."""
    return _State.signum


def _on_signal(signum: int, frame: Any) -> None:
    if _State.signum is not None:  # the second signal: stop now
        _restore()
        raise KeyboardInterrupt
    _State.signum = signum


def _restore() -> None:
    for signum, handler in _State.previous.items():
        signal.signal(signum, handler)
    _State.previous = {}


def stop_on_signals(function: F) -> F:
    """Decorator: run ``function`` with SIGINT / SIGTERM turned into a stop request (see the
    module docstring); raise `RunInterrupted` after it returns if one came."""

    @functools.wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if threading.current_thread() is not threading.main_thread():
            return function(*args, **kwargs)
        outermost = _State.depth == 0
        if outermost:
            _State.signum = None
            _State.previous = {s: signal.signal(s, _on_signal) for s in STOP_SIGNALS
                               if signal.getsignal(s) is not signal.SIG_IGN}
        _State.depth += 1
        received = None
        try:
            result = function(*args, **kwargs)
        finally:
            _State.depth -= 1
            if outermost:
                _restore()
                received, _State.signum = _State.signum, None
        if received is not None:
            raise RunInterrupted(received)
        return result

    return wrapper  # type: ignore[return-value]
