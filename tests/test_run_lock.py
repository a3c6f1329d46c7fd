"""One live run per run folder: the second process gets one line, a dead holder's lock is
taken over, a second holder in the same process is refused (or takes the folder over
explicitly), a folder made for a run that wrote nothing is removed, temps of killed writers are
removed when the lock is taken."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drp_models.runtime.atomic_write import temp_path
from drp_models.runtime.run_lock import LOCK_FILE, RunLock, RunLockedError

REPO = Path(__file__).resolve().parents[1]
HOLD = ("import sys, time\nfrom drp_models.runtime.run_lock import RunLock\n"
        "lock = RunLock(sys.argv[1])\nprint('held', flush=True)\ntime.sleep(120)\n")
TRY = ("import sys\nfrom drp_models.runtime.run_lock import RunLock, RunLockedError\n"
       "try:\n    RunLock(sys.argv[1])\nexcept RunLockedError as err:\n"
       "    print(err)\n    sys.exit(3)\n")


def _python(code: str, *args: str, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-c", code, *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)


def test_second_process_is_refused_with_one_line(tmp_path):
    run = tmp_path / "run"
    with RunLock(run):
        proc = _python(TRY, str(run))
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 3, err
        assert out.strip().count("\n") == 0
        assert f"{run} is in use by pid {os.getpid()}" in out and "another --logdir" in out
    proc = _python(TRY, str(run))  # released: the next process gets it
    assert proc.wait(timeout=60) == 0, proc.stderr.read()


def test_lock_of_a_killed_process_is_recovered(tmp_path):
    run = tmp_path / "run"
    holder = _python(HOLD, str(run))
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunLockedError, match=f"pid {holder.pid}"):
            RunLock(run)
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    finally:
        if holder.poll() is None:
            holder.kill()
    assert (run / LOCK_FILE).exists()  # the file stays; its lock went with the process
    with RunLock(run) as lock:
        assert lock.held
        assert str(os.getpid()) in (run / LOCK_FILE).read_text()


def test_a_second_holder_in_one_process_is_refused_or_takes_the_folder_over(tmp_path):
    run = tmp_path / "run"
    first = RunLock(run, owner="the first run")
    with pytest.raises(RunLockedError, match=r"in use by the first run in this process .*"
                       r"take_over=True"):
        RunLock(run)
    assert first.held
    second = RunLock(run, owner="the second run", take_over=True)
    assert second.held and not first.held and first.taken_over and not second.taken_over
    assert _python(TRY, str(run)).wait(timeout=60) == 3  # the process still holds it
    first.release()  # the old holder has nothing to give back
    assert second.held and _python(TRY, str(run)).wait(timeout=60) == 3
    with pytest.raises(RunLockedError, match="the second run"):
        RunLock(run)
    second.release()
    second.release()  # twice is fine
    assert _python(TRY, str(run)).wait(timeout=60) == 0


def test_a_holder_left_to_the_garbage_collector_gives_the_folder_back(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)

    class Run:  # a run object in a reference cycle: only the garbage collector frees it
        pass

    old = Run()
    old.me, old.lock = old, RunLock(run)
    del old
    with RunLock(run) as lock:  # refused only while a holder is reachable
        assert lock.held


def test_a_folder_made_for_the_run_and_left_empty_is_removed_on_release(tmp_path):
    made = tmp_path / "new" / "runs" / "a"
    RunLock(made).release()
    assert not (tmp_path / "new").exists()  # with the parents it made
    kept = tmp_path / "kept"
    with RunLock(kept):
        (kept / "config.json").write_text("{}")
    assert (kept / "config.json").is_file() and (kept / LOCK_FILE).is_file()
    existing = tmp_path / "existing"
    existing.mkdir()
    RunLock(existing).release()
    assert existing.is_dir()  # not made by the lock: left as it was, lock file and all


def test_taking_the_lock_removes_temps_of_killed_writers(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    torn = [temp_path(run / "checkpoints" / "step-000000040.pt", pid=proc.pid),
            run / "checkpoints" / "replay-000000040.npz.tmp",
            temp_path(run / "config.json", pid=proc.pid),
            temp_path(run / "pretrained" / "model.safetensors", pid=proc.pid)]
    for path in torn:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x" * 100)
    keep = run / "checkpoints" / "step-000000030.pt"
    keep.write_bytes(b"ok")
    start = time.time()
    with RunLock(run):
        assert not any(p.exists() for p in torn) and keep.exists()
    assert time.time() - start < 5
