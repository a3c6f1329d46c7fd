"""One live process per run folder: an OS file lock on ``<run>/.lock``, held for the run's life.

`RunLock(folder)` takes an exclusive ``flock`` on the lock file without waiting. A second process
on the same folder gets a one-line :class:`RunLockedError` naming the process that holds it. The
lock belongs to the open file, so the operating system releases it on any exit, kill -9 included:
a lock file left by a dead process is simply locked again by the next run. The file itself stays
(removing it would let two processes lock two different files of the same name); it records the
holder's pid, host, start time and command line, for the error message.

Inside one process the lock is re-entrant: holding a folder twice (a `Finetuner.from_env` that
resumes through `Finetuner.load`) counts, and the OS lock goes when the last holder releases it.

When the lock is taken, the temporary files that killed writers left in the run folder (and in
its ``checkpoints/`` and ``pretrained/`` folders) are deleted: no one else writes there now.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

from drp_models.runtime.atomic_write import as_write_error, ensure_folder, remove_stale_temps

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

LOCK_FILE = ".lock"
CLEANED_FOLDERS = (".", "checkpoints", "pretrained")

_held: dict[str, list] = {}  # real path of the folder -> [fd, holders]


class RunLockedError(RuntimeError):
    """Another live process holds the run folder."""


def _holder_description(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 65536).decode() or "{}")
    except (OSError, ValueError):
        return "another process"
    if not isinstance(info, dict) or "pid" not in info:
        return "another process"
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("started", 0)))
    where = f" on {info['host']}" if info.get("host") not in (None, socket.gethostname()) else ""
    command = str(info.get("command") or "")
    command = f": {command[:117]}..." if len(command) > 120 else (f": {command}" if command else "")
    return f"pid {info['pid']}{where}, since {started}{command}"


class RunLock:
    """The exclusive lock of one run folder (see the module docstring); release it with
    :meth:`release` or use it as a context manager."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._key: str | None = None
        folder = ensure_folder(self.folder)
        key = os.path.realpath(folder)
        if key in _held:
            _held[key][1] += 1
            self._key = key
            return
        path = folder / LOCK_FILE
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as err:
            raise as_write_error(err, path) from err
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder_description(fd)
                os.close(fd)
                raise RunLockedError(
                    f"{self.folder} is in use by {holder}; wait for that run to end, or use "
                    "another --logdir"
                ) from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        _held[key] = [fd, 1]
        self._key = key
        for name in CLEANED_FOLDERS:
            remove_stale_temps(folder / name, include_unowned=True)

    @property
    def held(self) -> bool:
        """Whether this handle still holds the folder."""
        return self._key is not None

    def release(self) -> None:
        """Give the folder back (safe to call twice)."""
        key, self._key = self._key, None
        entry = _held.get(key) if key is not None else None
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] <= 0:
            del _held[key]
            os.close(entry[0])  # closing the file releases the flock

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass
