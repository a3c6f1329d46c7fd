"""One live run per run folder: an OS file lock on ``<run>/.lock`` across processes, and one
holder per folder inside a process.

`RunLock(folder)` takes an exclusive ``flock`` on the lock file without waiting. A second process
on the same folder gets a one-line :class:`RunLockedError` naming the process that holds it. The
lock belongs to the open file, so the operating system releases it on any exit, kill -9 included:
a lock file left by a dead process is simply locked again by the next run. The file itself stays
while the folder holds anything else (it records the holder's pid, host, start time and command
line, for the error message); a folder this lock made and in which nothing else was written is
removed again on release, so that a run refused before its first write leaves nothing behind.

Inside one process the lock is held per run object: a second `RunLock` on a folder that a live
handle holds (a second `Finetuner` on the logdir of one still open, a pre-training run started
twice in a notebook) is refused with a `RunLockedError` that names the holder (``owner``) and
the ways out: close the first run, or pass ``take_over=True``, which moves the lock to the new
handle; the old handle then reports ``held`` False and ``taken_over`` True, and the run that owns
it refuses to write. A holder that nothing refers to any more (a run object left to the garbage
collector) releases the folder when it is collected; a refusal collects garbage once first.

When the lock is taken, the temporary files that killed writers left in the run folder (and in
its ``checkpoints/`` and ``pretrained/`` folders) are deleted: no one else writes there now.
"""

from __future__ import annotations

import gc
import json
import os
import socket
import sys
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

from drp_models.runtime.atomic_write import as_write_error, ensure_folder, remove_stale_temps

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

LOCK_FILE = ".lock"
CLEANED_FOLDERS = (".", "checkpoints", "pretrained")


@dataclass
class _Hold:
    """A folder this process holds: the locked file, and the handle holding it."""

    fd: int
    holder: weakref.ref
    owner: str
    since: float
    made: Path | None  # the outermost folder this process created for the run, if any


_held: dict[str, _Hold] = {}  # real path of the folder -> its hold


class RunLockedError(RuntimeError):
    """Another live process, or another live run of this process, holds the run folder."""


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


def _outermost_missing(folder: Path) -> Path | None:
    """The outermost of ``folder`` and its parents that does not exist yet (None: it exists)."""
    missing = None
    for path in (folder, *folder.parents):
        if path.exists():
            break
        missing = path
    return missing


def _lock_file(folder: Path, shown: Path) -> int:
    """An open descriptor of ``folder/.lock`` holding its exclusive flock."""
    path = folder / LOCK_FILE
    for _ in range(10):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as err:
            raise as_write_error(err, path) from err
        if fcntl is None:
            return fd
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder_description(fd)
            os.close(fd)
            raise RunLockedError(f"{shown} is in use by {holder}; wait for that run to end, or "
                                 "use another --logdir") from None
        try:  # the file a releasing holder removed is not the one the next run opens
            if os.fstat(fd).st_ino == os.stat(path).st_ino:
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)
    raise RunLockedError(f"{shown}: its lock file keeps being replaced; is another run starting "
                         "there?")


class RunLock:
    """The exclusive lock of one run folder (see the module docstring); release it with
    :meth:`release` or use it as a context manager.

    Args:
        folder: the run folder (created if missing).
        owner: what holds it, for the message a second holder in this process gets.
        take_over: take the folder from the live holder in this process instead of being
            refused (that holder stops writing there); another process is always refused.
    """

    def __init__(self, folder: str | Path, owner: str = "a run", take_over: bool = False
                 ) -> None:
        self.folder = Path(folder)
        self._key: str | None = None
        self._hold: _Hold | None = None
        self.taken_over = False
        made = _outermost_missing(self.folder)
        folder = ensure_folder(self.folder)
        key = os.path.realpath(folder)
        made = Path(os.path.realpath(made)) if made is not None else None
        current = _held.get(key)
        if current is not None and current.holder() is not None:
            gc.collect()  # a run object no one can reach any more lets go of the folder
            current = _held.get(key)
        if current is not None and current.holder() is not None and not take_over:
            since = time.strftime("%H:%M:%S", time.localtime(current.since))
            raise RunLockedError(
                f"{self.folder} is in use by {current.owner} in this process (since {since}); "
                "close that run first (its close()), or pass take_over=True to take the "
                "folder from it")
        if current is not None:  # taken over, or left by a holder being collected
            previous = current.holder()
            if previous is not None:
                previous.taken_over = True
            self._hold = _Hold(current.fd, weakref.ref(self), owner, time.time(), current.made)
            current.fd = -1  # now this handle's to close
        else:
            fd = _lock_file(folder, self.folder)
            info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                    "command": " ".join(sys.argv)}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
            self._hold = _Hold(fd, weakref.ref(self), owner, time.time(), made)
        _held[key] = self._hold
        self._key = key
        for name in CLEANED_FOLDERS:
            remove_stale_temps(folder / name, include_unowned=True)

    @property
    def held(self) -> bool:
        """Whether this handle still holds the folder (not released, not taken over)."""
        return self._hold is not None and _held.get(self._key) is self._hold

    @property
    def owner(self) -> str:
        """What holds the folder through this handle (named to a second holder)."""
        return self._hold.owner if self._hold is not None else ""

    @owner.setter
    def owner(self, text: str) -> None:
        if self._hold is not None:
            self._hold.owner = text

    def release(self) -> None:
        """Give the folder back (safe to call twice; nothing to do once taken over). A folder
        this process made for the run and left with nothing but the lock file is removed."""
        hold, self._hold = self._hold, None
        key, self._key = self._key, None
        if hold is None or _held.get(key) is not hold:
            return
        del _held[key]
        if hold.made is not None:
            _remove_if_unused(Path(key), hold.made)
        os.close(hold.fd)  # closing the file releases the flock

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass


def _remove_if_unused(folder: Path, made: Path) -> None:
    """Remove ``folder`` (still locked) if it holds only the lock file, then the empty folders
    above it up to ``made``, the outermost one the run created."""
    try:
        if {p.name for p in folder.iterdir()} != {LOCK_FILE}:
            return
        (folder / LOCK_FILE).unlink()
        folder.rmdir()
        parent = folder.parent
        while parent.is_relative_to(made):
            parent.rmdir()
            parent = parent.parent
    except OSError:  # someone else put something there: keep it
        return
