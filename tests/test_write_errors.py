"""Writers of videos, the simulator corpus, figures and the demo's results go through the one
atomic-write helper: a full disk or a read-only folder is a one-line `FileWriteError` naming the
file (or folder), no temporary file is left, and the file written before stays as it was.

Faults are injected through the helper's seam, ``drp_models.runtime.atomic_write._open_temp``,
which every writer opens its temporary file with (cv2 video writers included)."""

import errno
import fcntl
import os

import numpy as np
import pytest

import drp_models.runtime.atomic_write as aw
from drp_models.runtime.atomic_write import FileWriteError
from drp_models.runtime.run_folder import RunLogger

FAULTS = {"full": errno.ENOSPC, "read-only": errno.EROFS}


def _inject(monkeypatch, code: int, only: str = "") -> None:
    """Make the temporaries whose name contains ``only`` fail to open with ``code``."""
    real = aw._open_temp

    def failing(tmp, binary):
        if only in tmp.name:
            raise OSError(code, os.strerror(code), str(tmp))
        return real(tmp, binary)

    monkeypatch.setattr(aw, "_open_temp", failing)


def _check(err: FileWriteError, code: int, target) -> None:
    message = str(err)
    assert len(message.splitlines()) == 1 and err.errno == code
    if code == errno.ENOSPC:
        assert message.startswith("no space left on ")
        assert message.endswith(f"while writing {target}")
    else:
        assert message == f"cannot write in {target.parent}: read-only file system"


def _temps(folder) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if ".tmp" in p.name)


def _frames(seed: int, t: int = 6) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (t, 16, 16, 3), dtype=np.uint8)


@pytest.mark.parametrize("fault", FAULTS)
def test_video_io_write_video(tmp_path, monkeypatch, fault):
    from drp_models.data.video_io import read_video, write_video

    target = write_video(tmp_path / "clip.avi", _frames(0))
    before = target.read_bytes()
    _inject(monkeypatch, FAULTS[fault])
    with pytest.raises(FileWriteError) as info:
        write_video(target, _frames(1, t=9))
    _check(info.value, FAULTS[fault], target)
    assert target.read_bytes() == before and read_video(target, 16).shape[0] == 6
    assert _temps(tmp_path) == []


@pytest.mark.parametrize("fault", FAULTS)
def test_evaluation_write_video(tmp_path, monkeypatch, fault):
    from agents.run.evaluation import write_video

    target = write_video(list(_frames(0)), tmp_path / "eval.mp4")
    before = target.read_bytes()
    _inject(monkeypatch, FAULTS[fault])
    with pytest.raises(FileWriteError) as info:
        write_video(list(_frames(1)), target)
    _check(info.value, FAULTS[fault], target)
    assert target.read_bytes() == before and _temps(tmp_path) == []


TINY_SOURCE = "dmc-reacher-easy"


@pytest.mark.parametrize("fault", FAULTS)
def test_sim_corpus_videos(tmp_path, monkeypatch, fault):
    from drp_envs.sim_corpus import source_by_name
    from drp_models.data.sim_videos import render_corpus

    _inject(monkeypatch, FAULTS[fault])
    with pytest.raises(FileWriteError) as info:
        render_corpus(tmp_path, videos_per_source=1, frames=4, image_size=16,
                      sources=[source_by_name(TINY_SOURCE)], progress=False)
    _check(info.value, FAULTS[fault], tmp_path / f"{TINY_SOURCE}-0.mp4")
    assert list(tmp_path.iterdir()) == []


def test_sim_corpus_json_through_the_command(tmp_path, monkeypatch, capsys):
    from agents.apps.cli import main

    _inject(monkeypatch, errno.ENOSPC, only="labels")
    argv = ["videos", "--out", str(tmp_path), "--per-source", "1", "--frames", "4",
            "--image-size", "16", "--sources", TINY_SOURCE, "--quiet"]
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("drp videos: error: no space left on ")
    assert lines[0].endswith(f"while writing {tmp_path / 'labels.json'}")
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{TINY_SOURCE}-0.mp4"]


def test_stale_corpus_temps_are_removed_at_the_next_start(tmp_path):
    import subprocess
    import sys

    from drp_envs.sim_corpus import source_by_name
    from drp_models.data.sim_videos import render_corpus

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = aw.temp_path(tmp_path / f"{TINY_SOURCE}-5.mp4", pid=dead.pid)
    stale.write_bytes(b"cut short")
    render_corpus(tmp_path, videos_per_source=1, frames=4, image_size=16,
                  sources=[source_by_name(TINY_SOURCE)], progress=False)
    assert not stale.exists() and _temps(tmp_path) == []


def _run_folder(tmp_path):
    run = tmp_path / "run"
    with RunLogger(run, {"x": 1}, tensorboard=False) as logger:
        for step in (10, 20, 30):
            logger.log(step, {"pretrain/mae_loss": 1.0 / step, "eval/score": float(step),
                              "wm/loss_action": 2.0 / step})
    return run


@pytest.mark.parametrize("fault", FAULTS)
def test_pretrain_plot_losses(tmp_path, monkeypatch, fault):
    from drp_models.pretrain_report import plot_losses

    run = _run_folder(tmp_path)
    target = plot_losses(run)
    before = target.read_bytes()
    _inject(monkeypatch, FAULTS[fault])
    with pytest.raises(FileWriteError) as info:
        plot_losses(run)
    _check(info.value, FAULTS[fault], target)
    assert target.read_bytes() == before and _temps(tmp_path) == []


@pytest.mark.parametrize("fault", FAULTS)
def test_demo_learning_curve(tmp_path, monkeypatch, fault):
    from agents.apps.demo import write_learning_curve

    run = _run_folder(tmp_path)
    target = write_learning_curve(run, 0.5, (30, 4.0), tmp_path / "curve.png")
    before = target.read_bytes()
    _inject(monkeypatch, FAULTS[fault])
    with pytest.raises(FileWriteError) as info:
        write_learning_curve(run, 0.5, (40, 5.0), target)
    _check(info.value, FAULTS[fault], target)
    assert target.read_bytes() == before and _temps(tmp_path) == []


def test_demo_result_on_a_full_disk_releases_the_run(small_pretrained, tmp_path, monkeypatch):
    from agents.apps.demo import run_demo

    _inject(monkeypatch, errno.ENOSPC, only="result")
    with pytest.raises(FileWriteError) as info:
        run_demo(tmp_path, steps=10, episodes=1, pretrained=str(small_pretrained),
                 preset="tiny", episode_steps=10, eval_episode_steps=5, prefill=20,
                 eval_every=100, log_every=10)
    _check(info.value, errno.ENOSPC, tmp_path / "result.json")
    assert {"curve.png", "eval.mp4"} <= {p.name for p in tmp_path.iterdir()}
    assert not (tmp_path / "result.json").exists() and _temps(tmp_path) == []
    fd = os.open(tmp_path / "run" / ".lock", os.O_RDWR)  # the run folder's lock was released
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.close(fd)
