"""Atomic file writes: every file the project writes goes through this module.

``with atomic_write(path) as f: ...`` writes into a hidden temporary file beside ``path``
(``.<stem>.tmp-<pid><suffix>``), flushes and fsyncs it, and renames it over ``path``
(``os.replace``): a reader sees the old file or the new one, never a torn one. Whatever goes wrong
inside the block, the temporary file is removed. `atomic_path` does the same for writers that need
a file name rather than a file object (``cv2.VideoWriter``). New files get the usual mode (0666
less the umask), as ``open(path, "w")`` gives.

A process killed during a write (kill -9) cannot clean up: its temporary stays behind, named with
its pid. `remove_stale_temps` deletes the temporaries of processes that no longer exist; run
folders call it when they start (`drp_models.runtime.run_lock.RunLock`).

A file that cannot be read back (a torn write of an older version, a disk fault) is reported by
its reader as a one-line :class:`CorruptFileError` naming it. Errors of writing a user can act on
become a one-line :class:`FileWriteError` (an ``OSError``):

- a full disk or quota: ``no space left on DEVICE while writing FILE``;
- a read-only or not writable folder: ``cannot write in FOLDER: read-only file system``;
- a folder to make that is a file or lies under one (`ensure_folder`): ``PATH is a file, not a
  folder`` (the wording of :mod:`drp_envs.output_paths`).
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from drp_envs.output_paths import folder_problem

_TEMP_NAME = re.compile(r"^\.(?P<stem>.+)\.tmp-(?P<pid>\d+)(?P<suffix>\.[^.]*)?$")
_UNOWNED_TEMP = re.compile(r"^\.?.+\.tmp$")  # temporaries of older versions: no pid in the name
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
_NOT_WRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)


class CorruptFileError(ValueError):
    """A file the project wrote cannot be read back (cut short, zero bytes, overwritten); ``path``
    is the bad file and ``str()`` one line naming it, then ``advice`` (what to do) if given."""

    def __init__(self, path: str | Path, problem: str, advice: str = "") -> None:
        self.path, self.problem, self.advice = Path(path), problem, advice
        super().__init__(f"{self.path} is unreadable ({problem})" + (f"; {advice}" if advice
                                                                      else ""))


class FileWriteError(OSError):
    """A write failed for a reason the user can fix (full disk, read-only folder); ``str()`` is
    one line naming the device or folder and the file."""

    def __init__(self, code: int, message: str, filename: str | None = None) -> None:
        super().__init__(code, message, filename)
        self.message = message

    def __str__(self) -> str:
        return self.message


def temp_path(path: str | Path, pid: int | None = None) -> Path:
    """The temporary file `atomic_write` uses for ``path`` (hidden, keeps the suffix)."""
    path = Path(path)
    pid = os.getpid() if pid is None else pid
    return path.with_name(f".{path.stem}.tmp-{pid}{path.suffix}")


def device_of(path: str | Path) -> str:
    """The file system holding ``path``, as ``SOURCE (mounted at MOUNTPOINT)`` where the mount
    table can be read, else the mount point alone."""
    target = Path(os.path.realpath(path))
    while not target.exists() and target != target.parent:
        target = target.parent
    mount = target
    while not os.path.ismount(mount) and mount != mount.parent:
        mount = mount.parent
    try:
        with open("/proc/mounts", encoding="utf-8") as f:
            for line in f:
                fields = line.split()
                if len(fields) >= 2 and fields[1] == str(mount):
                    return f"{fields[0]} (mounted at {mount})"
    except OSError:
        pass
    return str(mount)


def as_write_error(err: OSError, path: str | Path) -> OSError:
    """``err`` as a one-line `FileWriteError` when it is a full disk or a folder that cannot be
    written; other errors are returned unchanged."""
    if isinstance(err, FileWriteError):
        return err
    path = Path(path)
    if err.errno in _NO_SPACE:
        return FileWriteError(err.errno, f"no space left on {device_of(path)} while writing "
                              f"{path}", str(path))
    if err.errno in _NOT_WRITABLE:
        failed = Path(err.filename) if err.filename else path
        folder = failed if failed.is_dir() else failed.parent
        reason = (err.strerror or os.strerror(err.errno)).lower()
        return FileWriteError(err.errno, f"cannot write in {folder}: {reason}", str(path))
    return err


def ensure_folder(folder: str | Path) -> Path:
    """``mkdir -p folder``, with a one-line `FileWriteError` naming the folder when it cannot be
    made: a full disk, a read-only place, or a path that is a file or lies under one."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        problem = folder_problem(folder) if err.errno in (errno.EEXIST, errno.ENOTDIR) else None
        if problem is not None:
            raise FileWriteError(err.errno, problem, str(folder)) from err
        raise as_write_error(err, folder) from err
    return folder


class _RecordingFile:
    """A file object that remembers the first OSError of its writes: libraries that turn it into
    their own error (zip writers, serializers) cannot hide a full disk."""

    def __init__(self, raw: IO[Any]) -> None:
        self._raw = raw
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        try:
            return self._raw.write(data)
        except OSError as err:
            self.error = self.error or err
            raise

    def __getattr__(self, name: str) -> Any:
        return getattr(self._raw, name)


def _open_temp(tmp: Path, binary: bool) -> IO[Any]:
    """Open the temporary file for writing (truncated, mode 0666 less the umask). Tests replace
    this function to inject write errors such as a full disk."""
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0), 0o666)
    return os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8")


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Write ``path`` atomically: ``with atomic_write(p) as f: f.write(...)``.

    ``mode`` is ``"wb"`` (bytes) or ``"w"`` (UTF-8 text). Missing parent folders are created. On
    any error the temporary file is removed and ``path`` is left as it was; a full disk or an
    unwritable folder raises `FileWriteError`."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    ensure_folder(path.parent)
    tmp = temp_path(path)
    recorder: _RecordingFile | None = None
    try:
        try:
            raw = _open_temp(tmp, binary=mode == "wb")
        except OSError as err:
            raise as_write_error(err, path) from err
        recorder = _RecordingFile(raw)
        try:
            yield recorder  # type: ignore[misc]
            raw.flush()
            os.fsync(raw.fileno())
        finally:
            raw.close()
        os.replace(tmp, path)
        _fsync_folder(path.parent)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        recorded = recorder.error if recorder is not None else None
        if recorded is not None and recorded.errno in _NO_SPACE + _NOT_WRITABLE:
            raise as_write_error(recorded, path) from err
        if isinstance(err, OSError) and not isinstance(err, FileWriteError):
            translated = as_write_error(err, path)
            if translated is not err:
                raise translated from err
        raise


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Like `atomic_write` for writers that take a file name: yields the temporary path (same
    suffix as ``path``), renamed over ``path`` when the block ends without error. A writer that
    produced no file, or one that left the disk full, raises (the file may be cut short)."""
    path = Path(path)
    ensure_folder(path.parent)
    tmp = temp_path(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise OSError(errno.EIO, f"the writer produced no file for {path}")
        if _disk_full(path.parent):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_folder(path.parent)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError):
            translated = as_write_error(err, path)
            if translated is not err:
                raise translated from err
        raise


def _disk_full(folder: Path) -> bool:
    try:
        stats = os.statvfs(folder)
    except (OSError, AttributeError):
        return False
    return stats.f_bavail == 0


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    with atomic_write(path, "w") as f:
        f.write(text)
    return Path(path)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    except OSError:
        return False
    return True


def is_temp_file(path: str | Path) -> bool:
    """Whether ``path`` is named like a temporary file of `atomic_write`."""
    return _TEMP_NAME.match(Path(path).name) is not None


def remove_stale_temps(folder: str | Path, include_unowned: bool = False) -> list[Path]:
    """Delete the temporary files in ``folder`` whose writing process no longer exists.

    ``include_unowned``: also delete ``*.tmp`` files that carry no pid (left by older versions);
    pass it only for a folder no other process writes into (a locked run folder). Returns the
    deleted paths."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for entry in folder.iterdir():
        if not entry.is_file():
            continue
        match = _TEMP_NAME.match(entry.name)
        stale = (match is not None and not _alive(int(match.group("pid")))) or (
            match is None and include_unowned and _UNOWNED_TEMP.match(entry.name) is not None)
        if stale:
            try:
                entry.unlink()
            except FileNotFoundError:
                continue
            removed.append(entry)
    return sorted(removed)
