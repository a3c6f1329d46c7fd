"""How a ``drp`` command reports what the user can act on: one ``drp <command>: error: ...`` line
on stderr and exit code 2 instead of a traceback; a run stopped by a signal exits with 128 + the
signal number; warnings print as one ``drp: warning: ...`` line each; a usage error that
argparse finds (a missing option, a value of the wrong type) is one line too
(:class:`CommandParser`).

The errors that count, wherever they are raised: a run folder held by another process
(`RunLockedError`), a file that cannot be read back (`CorruptFileError`), and a write that failed
for a full disk or an unwritable folder (`FileWriteError`, or the same ``OSError`` raised by a
library that writes its own files, such as TensorBoard's). Each command still checks its own
arguments and reports a bad one the same way (a ``ValueError`` before any work starts).
"""

from __future__ import annotations

import argparse
import errno
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

from drp_models.runtime.atomic_write import CorruptFileError, FileWriteError, as_write_error
from drp_models.runtime.run_lock import RunLockedError
from drp_models.runtime.stop_signals import RunInterrupted

EXIT_USAGE = 2
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS)


def user_error_message(err: BaseException) -> str | None:
    """The one line for an error the user can act on, or None (a bug: keep its traceback)."""
    if isinstance(err, RunLockedError | CorruptFileError | FileWriteError):
        return str(err)
    if isinstance(err, OSError) and err.errno in _WRITE_ERRNOS and err.filename:
        return str(as_write_error(err, Path(err.filename)))
    return None


class CommandParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line, ``<prog>: error: <message> (see
    <prog> --help)``, with exit code 2 (argparse prints the whole usage first). Its subcommand
    parsers are of this class too."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {' '.join(message.split())} (see "
                              f"{self.prog} --help)\n")


def report(command: str, message: str) -> int:
    """Print ``drp <command>: error: <message>`` on stderr, on one line; returns the exit code
    2."""
    print(f"drp {command}: error: {' '.join(str(message).split())}", file=sys.stderr)
    return EXIT_USAGE


def report_interrupt(command: str, err: KeyboardInterrupt, where: str = "") -> int:
    """One line for a run stopped by SIGINT / SIGTERM; returns 128 + the signal number."""
    if isinstance(err, RunInterrupted):
        print(f"drp {command}: {err}{where}", file=sys.stderr)
        return err.exit_code
    print(f"drp {command}: interrupted", file=sys.stderr)
    return 130


def _one_line(message: Any, category: type[Warning], *args: Any, **kwargs: Any) -> str:
    return f"drp: warning: {message}\n"


@contextmanager
def one_line_warnings() -> Iterator[None]:
    """Within the block, warnings print as ``drp: warning: <message>`` (no source line)."""
    previous = warnings.formatwarning
    warnings.formatwarning = _one_line  # type: ignore[assignment]
    try:
        yield
    finally:
        warnings.formatwarning = previous
