"""Fine-tuning runs that never lose data, and the ``drp`` command's one-line errors: a lock per
run folder (two real ``drp finetune`` processes), SIGINT saves, damaged checkpoints and replays
fall back, resume arguments are checked, ``drp eval`` needs the agent only."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import drp_models.runtime.atomic_write as aw
from agents.apps.cli import main
from agents.run.finetuner import Finetuner
from agents.run.persistence import ResumeMismatchError
from agents.run.replay import ReplayBuffer
from drp_models.runtime.atomic_write import CorruptFileError
from drp_models.runtime.checkpoint import (
    CheckpointFallbackWarning,
    latest_checkpoint,
    load_checkpoint,
)
from drp_models.runtime.run_lock import LOCK_FILE

REPO = Path(__file__).resolve().parents[1]
ENV = "DRP/Reach-v0"
FT = dict(variant="scratch", preset="tiny", seq_len=4, replay_capacity=500, prefill=10,
          episode_steps=10, eval_episode_steps=5, eval_episodes=1, eval_every=10**6,
          eval_video=False, log_every=5, checkpoint_every=10)
CLI_SETS = [f"--set={k}={v}" for k, v in FT.items() if k not in ("variant", "preset")]
CLI = ["finetune", "--env", ENV, "--variant", "scratch", "--preset", "tiny", "--eval-episodes",
       "1", "--quiet", *CLI_SETS]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A seed-0 scratch run trained to 30 env steps: checkpoints (and replays) at 20 and 30."""
    logdir = tmp_path_factory.mktemp("ft") / "run"
    ft = Finetuner.from_env(ENV, logdir=logdir, seed=0, **FT)
    ft.train(30, progress=False)
    ft.close()
    return logdir


@pytest.fixture()
def run(finished_run, tmp_path) -> Path:
    """A copy of `finished_run` to damage."""
    return Path(shutil.copytree(finished_run, tmp_path / "run"))


def _one_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "random":
        path.write_bytes(os.urandom(len(data)))
    elif how == "bit-flip":
        flipped = bytearray(data)
        flipped[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(flipped))


# ------------------------------------------------------------------- damaged files fall back
@pytest.mark.parametrize("how", ["truncated", "empty", "random", "bit-flip"])
def test_damaged_latest_checkpoint_falls_back_and_is_kept_aside(run, how):
    newest = run / "checkpoints" / "step-000000030.pt"
    _damage(newest, how)
    with pytest.raises(CorruptFileError, match="step-000000030.pt is unreadable"):
        load_checkpoint(newest)
    with pytest.warns(CheckpointFallbackWarning, match=r"step-000000030\.pt is unreadable.*"
                      r"moved aside to step-000000030\.pt\.corrupt"):
        ft = Finetuner.from_env(ENV, logdir=run)
    assert ft.env_steps == 20 and len(ft.replay) > 20
    assert (run / "checkpoints" / "step-000000030.pt.corrupt").is_file()
    ft.train(25, progress=False)
    assert latest_checkpoint(run).name == "step-000000025.pt"
    ft.close()


def test_truncated_replay_falls_back_to_the_previous_pair(run):
    replay = run / "checkpoints" / "replay-000000030.npz"
    _damage(replay, "truncated")
    with pytest.raises(CorruptFileError, match="replay-000000030.npz is unreadable"):
        ReplayBuffer.load(replay)
    with pytest.warns(CheckpointFallbackWarning, match="replay-000000030.npz"):
        ft = Finetuner.from_env(ENV, logdir=run)
    assert ft.env_steps == 20
    assert (run / "checkpoints" / "replay-000000030.npz.corrupt").is_file()
    ft.close()


def test_every_checkpoint_damaged_is_one_line(run, capsys):
    for path in (run / "checkpoints").glob("step-*.pt"):
        _damage(path, "empty")
    with pytest.warns(CheckpointFallbackWarning):
        assert main([*CLI, "--logdir", str(run), "--steps", "40"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "no older checkpoint" in err and "step-000000030.pt" in err


def test_eval_skips_a_damaged_checkpoint_and_changes_nothing(run, capsys):
    _damage(run / "checkpoints" / "step-000000030.pt", "truncated")
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    with pytest.warns(CheckpointFallbackWarning, match=r"step-000000030\.pt is unreadable .*; "
                      "skipped"):
        assert main(["eval", "--checkpoint", str(run), "--episodes", "1"]) == 0
    assert "score" in capsys.readouterr().out
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before


def test_eval_of_a_damaged_checkpoint_file_is_one_line(run, capsys):
    path = run / "checkpoints" / "step-000000030.pt"
    _damage(path, "random")
    assert main(["eval", "--checkpoint", str(path), "--episodes", "1"]) == 2
    assert f"{path} is unreadable" in _one_line(capsys.readouterr().err)


# ----------------------------------------------------------------------- drp eval: agent only
def test_eval_reads_no_replay_and_accepts_a_checkpoint_without_one(run, capsys, monkeypatch):
    for replay in (run / "checkpoints").glob("replay-*.npz"):
        replay.unlink()

    def no_replay(*args, **kwargs):
        raise AssertionError("drp eval read a replay")

    monkeypatch.setattr(ReplayBuffer, "load", no_replay)
    assert main(["eval", "--checkpoint", str(run), "--episodes", "1"]) == 0
    assert "score" in capsys.readouterr().out


def test_eval_env_with_another_action_size_is_one_line(run, capsys):
    assert main(["eval", "--checkpoint", str(run), "--env", "DRP/WalkerRun-v0",
                 "--episodes", "1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "DRP/WalkerRun-v0" in line and "4 dimensions" in line


# --------------------------------------------------------------------- resume with arguments
def test_resume_with_contradicting_arguments_lists_them(run):
    with pytest.raises(ResumeMismatchError, match="seed: run 0, given 5"):
        Finetuner.from_env(ENV, logdir=run, seed=5)
    with pytest.raises(ResumeMismatchError, match=r"num_envs: run 1, given 2"):
        Finetuner.from_env(ENV, logdir=run, num_envs=2)
    with pytest.raises(ResumeMismatchError, match=r"from --preset small\): .*batch_size: run 2, "
                       r"given 16"):
        Finetuner.from_env(ENV, logdir=run, preset="small")
    with pytest.raises(ResumeMismatchError, match="train_every: run 5, given 7"):
        Finetuner.from_env(ENV, logdir=run, train_every=7)
    # the same settings again, or none at all, resume it
    Finetuner.from_env(ENV, logdir=run, seed=0, preset="tiny", **{
        k: v for k, v in FT.items() if k not in ("variant", "preset")}).close()


def test_bookkeeping_changes_are_applied_and_recorded(run):
    ft = Finetuner.from_env(ENV, logdir=run, eval_every=25, log_every=7)
    assert (ft.config.eval_every, ft.config.log_every) == (25, 7)
    ft.train(32, progress=False)
    ft.close()
    recorded = json.loads((run / "config.json").read_text())
    changes = {c["field"]: (c["env_step"], c["from"], c["to"]) for c in recorded["resume_changes"]}
    assert changes == {"eval_every": (30, 10**6, 25), "log_every": (30, 5, 7)}
    assert recorded["finetune"]["eval_every"] == 25
    state = load_checkpoint(latest_checkpoint(run))
    assert len(state["resume_changes"]) == 2
    again = Finetuner.from_env(ENV, logdir=run)
    assert again.config.eval_every == 25 and len(again.resume_changes) == 2
    again.close()


def test_cli_resume_with_another_seed_is_one_line_and_no_seed_keeps_the_run(run, capsys):
    assert main([*CLI, "--logdir", str(run), "--steps", "35", "--seed", "5"]) == 2
    assert "seed: run 0, given 5" in _one_line(capsys.readouterr().err)
    assert main([*CLI, "--logdir", str(run), "--steps", "35"]) == 0
    out = capsys.readouterr().out
    assert "resuming" in out and "seed 0 after 35 steps" in out


def test_run_config_records_the_thread_count(finished_run):
    recorded = json.loads((finished_run / "config.json").read_text())
    assert recorded["torch_threads"] == torch.get_num_threads()


# ------------------------------------------------------------- real processes on one folder
def _drp(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    # A suite started in the background (``cmd &``) runs with SIGINT ignored, which children
    # inherit; the run under test gets the default disposition a terminal's Ctrl-C meets.
    return subprocess.Popen([sys.executable, "-m", "agents.apps.cli", *args], cwd=REPO, env=env,
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def _wait_for(predicate, proc: subprocess.Popen, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def test_two_finetune_processes_on_one_logdir_and_sigint_saves(tmp_path):
    logdir = tmp_path / "run"
    first = _drp(*CLI, "--logdir", str(logdir), "--seed", "0", "--steps", "1000000",
                 "--set", "checkpoint_every=1000000")
    try:
        _wait_for(lambda: f'"pid": {first.pid}' in _read(logdir / LOCK_FILE), first)
        second = _drp(*CLI, "--logdir", str(logdir), "--seed", "1", "--steps", "20")
        out, err = second.communicate(timeout=120)
        assert second.returncode == 2, err
        line = _one_line(err)
        assert f"{logdir} is in use by pid {first.pid}" in line
        _wait_for(lambda: _read(logdir / "metrics.jsonl").strip(), first)  # it is training
        first.send_signal(signal.SIGINT)
        out, err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130, err
    assert "stopped by SIGINT after saving a checkpoint" in _one_line(err)
    saved = latest_checkpoint(logdir)  # written on the signal: checkpoint_every was never met
    assert saved is not None and json.loads((logdir / "config.json").read_text())["seed"] == 0
    step = int(saved.stem.split("-")[1])
    ft = Finetuner.from_env(ENV, logdir=logdir)  # the lock went with the process
    assert ft.env_steps == step > 0 and ft.seed == 0
    taken = subprocess.run([sys.executable, "-c", "from drp_models.runtime.run_lock import "
                            f"RunLock; RunLock({str(logdir)!r})"], cwd=REPO, capture_output=True,
                           text=True)
    assert taken.returncode != 0 and f"in use by pid {os.getpid()}" in taken.stderr
    ft.close()


def test_a_signal_during_the_warm_up_stops_after_one_update_and_resume_owes_the_rest(
        tmp_path, monkeypatch):
    """A stop signal (SIGTERM here: unlike SIGINT it is not ignored when the suite runs in the
    background) in the middle of the warm-up updates stops after the update in progress, not
    after the whole warm-up; the updates still owed are made on resume, so the resumed run ends
    with as many updates as one never interrupted."""
    from drp_models.runtime.stop_signals import RunInterrupted

    kw = dict(FT, warmup_updates=6, seed=0)
    real_update = Finetuner.update
    calls = []

    def update_then_signal(self):
        calls.append(1)
        if len(calls) == 2:
            signal.raise_signal(signal.SIGTERM)
        return real_update(self)

    ft = Finetuner.from_env(ENV, logdir=tmp_path / "cut", **kw)
    monkeypatch.setattr(Finetuner, "update", update_then_signal)
    with pytest.raises(RunInterrupted):
        ft.train(30, progress=False)
    assert ft.updates == 2 and ft.env_steps == kw["prefill"]
    ft.close()
    monkeypatch.setattr(Finetuner, "update", real_update)
    resumed = Finetuner.from_env(ENV, logdir=tmp_path / "cut")
    assert resumed.updates == 2
    resumed.train(30, progress=False)
    whole = Finetuner.from_env(ENV, logdir=tmp_path / "whole", **kw)
    whole.train(30, progress=False)
    assert resumed.updates == whole.updates == 6 + (30 - kw["prefill"]) // 5
    resumed.close()
    whole.close()


# -------------------------------------------------------------------------- one-line errors
@pytest.mark.parametrize("extra, needle", [
    (["--device", "bogus"], "unknown device 'bogus'"),
    (["--eval-episodes", "0"], "--eval-episodes must be >= 1"),
    (["--set", "episode_steps=0"], "episode_steps must be >= 1"),
    (["--set", "eval_episode_steps=-3"], "eval_episode_steps must be >= 1"),
    (["--set", "episode_steps=600"], "longer than the episodes of DRP/Reach-v0 (500 steps)"),
])
def test_finetune_bad_input_is_one_line(tmp_path, capsys, extra, needle):
    assert main([*CLI, "--logdir", str(tmp_path / "r"), "--steps", "10", *extra]) == 2
    assert needle in _one_line(capsys.readouterr().err)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_one_line(tmp_path, capsys):
    assert main([*CLI, "--logdir", str(tmp_path / "r"), "--steps", "10", "--device", "cuda"]) == 2
    assert "CUDA is not available" in _one_line(capsys.readouterr().err)
    assert main(["eval", "--checkpoint", str(tmp_path), "--device", "cuda"]) == 2
    assert "CUDA is not available" in _one_line(capsys.readouterr().err)


def test_a_run_that_makes_no_update_says_so(tmp_path, capsys):
    assert main([*CLI, "--logdir", str(tmp_path / "r"), "--steps", "15",
                 "--set", "seq_len=200"]) == 0
    captured = capsys.readouterr()
    assert "no update was made in 15 env steps" in captured.err and "seq_len=200" in captured.err
    assert "(0 updates)" in captured.out


@pytest.mark.parametrize("argv, needle", [
    (["demo", "--steps", "-5"], "--steps must be >= 1"),
    (["demo", "--episodes", "0"], "--episodes must be >= 1"),
])
def test_demo_bad_input_is_one_line(argv, needle, capsys):
    assert main(argv) == 2
    assert needle in _one_line(capsys.readouterr().err)


def test_demo_out_that_is_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "f")]) == 2
    assert "is a file" in _one_line(capsys.readouterr().err)


def test_full_disk_during_a_run_is_one_line(tmp_path, capsys, monkeypatch):
    def full(tmp, binary):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(aw, "_open_temp", full)
    assert main([*CLI, "--logdir", str(tmp_path / "r"), "--steps", "10"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "no space left on" in line and "while writing" in line and str(tmp_path) in line


def test_read_only_folder_is_one_line_naming_it(tmp_path, capsys, monkeypatch):
    def read_only(tmp, binary):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp))

    monkeypatch.setattr(aw, "_open_temp", read_only)
    assert main([*CLI, "--logdir", str(tmp_path / "r"), "--steps", "10"]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"drp finetune: error: cannot write in {tmp_path / 'r'}: read-only file system")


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


def test_unwritable_logdir_for_real(tmp_path, capsys):
    folder = _read_only_folder(tmp_path)
    try:
        assert main([*CLI, "--logdir", str(folder / "run"), "--steps", "10"]) == 2
        assert f"cannot write in {folder}" in _one_line(capsys.readouterr().err)
    finally:
        folder.chmod(0o755)


def test_a_library_write_error_is_one_line(capsys, monkeypatch):
    import agents.apps.plotting

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", "/ro/events.out")

    monkeypatch.setattr(agents.apps.plotting, "plot_runs", denied)
    assert main(["plot", "x", "--out", "y.png"]) == 2
    assert _one_line(capsys.readouterr().err) == (
        "drp plot: error: cannot write in /ro: permission denied")


# --------------------------------------------------------------------------------- replay file
@pytest.mark.parametrize("how", ["truncated", "empty", "random"])
def test_damaged_replay_file_is_one_line_naming_it(finished_run, tmp_path, how):
    path = tmp_path / "replay.npz"
    shutil.copy(finished_run / "checkpoints" / "replay-000000030.npz", path)
    _damage(path, how)
    with pytest.raises(CorruptFileError) as info:
        ReplayBuffer.load(path)
    assert str(info.value).startswith(f"{path} is unreadable (")
    assert len(str(info.value).splitlines()) == 1


def test_replay_docstring_states_the_bytes_of_a_step():
    import re

    import gymnasium as gym

    import agents.run.replay

    stated = re.search(r"4-dim actions: ([\d,]+) bytes a step", agents.run.replay.__doc__).group(1)
    env = gym.make(ENV)
    replay = ReplayBuffer(10, env.observation_space, env.action_space.shape[0], seq_len=4)
    env.close()
    assert env.action_space.shape == (4,)
    assert int(stated.replace(",", "")) == replay.bytes_per_transition
