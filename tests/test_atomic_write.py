"""The one atomic-write helper: temp cleanup on failure, full disk and read-only folders as one
line, stale temps of dead processes, the usual file mode; and every writer of the project that
goes through it (checkpoints, replay, pre-trained weights, run config)."""

import errno
import io
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import drp_models.runtime.atomic_write as aw
from agents.run.replay import ReplayBuffer
from drp_models.runtime.atomic_write import (
    FileWriteError,
    atomic_path,
    atomic_write,
    remove_stale_temps,
    temp_path,
    write_text,
)
from drp_models.runtime.checkpoint import checkpoint_path, load_checkpoint, save_checkpoint
from drp_models.runtime.run_folder import RunLogger


class _FullDisk(io.RawIOBase):
    """A raw file that takes ``room`` bytes, then fails like a full disk (ENOSPC)."""

    def __init__(self, path, room: int) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        self.room = room

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        data = bytes(data)
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return os.write(self._fd, data)

    def fileno(self) -> int:
        return self._fd

    def close(self) -> None:
        if not self.closed:
            super().close()
            os.close(self._fd)


def _full_disk_file(tmp, binary):
    buffered = io.BufferedWriter(_FullDisk(tmp, 1000), buffer_size=256)
    return buffered if binary else io.TextIOWrapper(buffered, encoding="utf-8")


@pytest.fixture()
def full_disk(monkeypatch):
    """Every atomic write gets 1000 bytes of room, then ENOSPC (through the injectable seam
    ``drp_models.runtime.atomic_write._open_temp``)."""
    monkeypatch.setattr(aw, "_open_temp", _full_disk_file)


def _leftovers(folder):
    return sorted(p.name for p in folder.rglob("*") if ".tmp" in p.name)


def test_write_replaces_and_keeps_the_usual_mode(tmp_path):
    target = tmp_path / "a" / "b.json"
    write_text(target, "one")
    write_text(target, "two")
    assert target.read_text() == "two" and _leftovers(tmp_path) == []
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_an_error_inside_the_block_removes_the_temp_and_keeps_the_old_file(tmp_path):
    target = tmp_path / "x.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="boom"), atomic_write(target) as f:
        f.write(b"half")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old" and _leftovers(tmp_path) == []


def test_full_disk_is_one_line_naming_device_and_file(tmp_path, full_disk):
    target = checkpoint_path(tmp_path, 5)
    with pytest.raises(FileWriteError) as info:
        save_checkpoint(target, {"w": torch.zeros(10_000)})
    message = str(info.value)
    assert message.startswith("no space left on ") and message.endswith(f"while writing {target}")
    assert len(message.splitlines()) == 1 and info.value.errno == errno.ENOSPC
    assert not target.exists() and _leftovers(tmp_path) == []


def test_replay_save_on_a_full_disk_leaves_no_temp(tmp_path, full_disk):
    space = gym.spaces.Dict({"pixels": gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)})
    replay = ReplayBuffer(64, space, 2, seq_len=4)
    for t in range(20):
        replay.add({"pixels": np.full((8, 8, 3), t, np.uint8)}, np.zeros(2, np.float32), 0.0,
                   t == 0, False)
    with pytest.raises(FileWriteError, match="no space left on .* while writing .*replay.npz"):
        replay.save(tmp_path / "replay.npz")
    assert list(tmp_path.iterdir()) == []


def test_weights_and_config_writers_on_a_full_disk(tmp_path, full_disk):
    from drp_models.config import get_preset
    from drp_models.model import DRPModel
    from drp_models.pretrained import save_pretrained

    with pytest.raises(FileWriteError, match="model.safetensors"):
        save_pretrained(DRPModel(get_preset("small")), tmp_path / "w")
    with pytest.raises(FileWriteError, match="config.json"):
        RunLogger(tmp_path / "run", {"x": "y" * 5000}, tensorboard=False)
    assert _leftovers(tmp_path) == []


def test_read_only_folder_is_one_line_naming_it(tmp_path, monkeypatch):
    def read_only(tmp, binary):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp))

    monkeypatch.setattr(aw, "_open_temp", read_only)
    with pytest.raises(FileWriteError) as info:
        write_text(tmp_path / "sub" / "f.txt", "x")
    assert str(info.value) == f"cannot write in {tmp_path / 'sub'}: read-only file system"


def _read_only_folder(tmp_path):
    """A folder with mode 0555, or a skip where this process writes into it anyway (root with
    CAP_DAC_OVERRIDE)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        (folder / "probe").touch()
    except PermissionError:
        return folder
    folder.chmod(0o755)
    pytest.skip("this process writes into read-only folders")


def test_unwritable_folder_for_real(tmp_path):
    folder = _read_only_folder(tmp_path)
    try:
        with pytest.raises(FileWriteError, match=f"cannot write in {folder}: permission denied"):
            write_text(folder / "f.txt", "x")
        with pytest.raises(FileWriteError, match=f"cannot write in {folder}"):
            write_text(folder / "new" / "f.txt", "x")
    finally:
        folder.chmod(0o755)


def test_atomic_path_for_writers_that_need_a_name(tmp_path):
    target = tmp_path / "clip.mp4"
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".mp4" and tmp.name.startswith(".")
        tmp.write_bytes(b"video")
    assert target.read_bytes() == b"video" and _leftovers(tmp_path) == []
    with pytest.raises(OSError, match="produced no file"), atomic_path(tmp_path / "none.mp4"):
        pass


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_temps_of_dead_processes_are_removed(tmp_path):
    dead = temp_path(tmp_path / "step-000000010.pt", pid=_dead_pid())
    old_style = tmp_path / f".step-000000020.pt.tmp-{_dead_pid()}"  # before this helper
    live = temp_path(tmp_path / "replay-000000010.npz", pid=os.getppid())
    unowned = tmp_path / "replay-000000030.npz.tmp"
    for p in (dead, old_style, live, unowned):
        p.write_bytes(b"torn")
    assert remove_stale_temps(tmp_path) == sorted([dead, old_style])
    assert live.exists() and unowned.exists()
    assert remove_stale_temps(tmp_path, include_unowned=True) == [unowned]
    assert live.exists()


def test_checkpoint_written_by_the_helper_loads(tmp_path):
    path = save_checkpoint(checkpoint_path(tmp_path, 1), {"step": 1, "w": torch.ones(3)})
    assert load_checkpoint(path)["step"] == 1 and _leftovers(tmp_path) == []
