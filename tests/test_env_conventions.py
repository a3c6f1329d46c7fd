"""Gymnasium conventions: vector envs with the default context, workers that die with their
parent, pickling, use after close, render modes, RecordVideo."""

import copy
import os
import pickle
import select
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

import drp_envs  # noqa: F401  (registers the ids)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _python(code: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [ROOT, env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=timeout
    )


def test_async_vector_env_with_gymnasiums_default_context_does_not_hang():
    # Gymnasium builds one env in the parent (to read the spaces), then forks the workers: the
    # parent must not hold a GL context by then.
    done = _python(
        "import gymnasium as gym, numpy as np, drp_envs\n"
        "for env_id in ('DRP/WalkerRun-v0', 'DRP/DrawerOpen-v0'):\n"
        "    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode='async', image_size=32,\n"
        "                        num_points=4, patch_size=8)\n"
        "    obs, _ = envs.reset(seed=0)\n"
        "    obs, *_ = envs.step(envs.action_space.sample())\n"
        "    assert obs['pixels'].shape == (2, 32, 32, 3)\n"
        "    assert not np.array_equal(obs['pixels'][0], obs['pixels'][1])\n"
        "    envs.close()\n"
        "print('ok')\n",
        timeout=180,
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie is dead
    except FileNotFoundError:
        return False


VECTOR_PARENT = (
    "import sys, time, gymnasium as gym, drp_envs\n"
    "envs = gym.make_vec('DRP/Reach-v0', num_envs=2, vectorization_mode='async',\n"
    "                    image_size=32, num_points=4, patch_size=8)\n"
    "envs.reset(seed=0)\n"
    "print(*[p.pid for p in envs.processes], flush=True)\n"
    "time.sleep(120)\n"
)
# A worker busy elsewhere (here: asleep, as one stuck in a long step would be) never reads the
# pipe that would tell it its parent is gone.
BUSY_PARENT = (
    "import multiprocessing, time\n"
    "def work():\n"
    "    import gymnasium as gym, drp_envs\n"
    "    env = gym.make('DRP/Reach-v0', image_size=32, num_points=4, patch_size=8)\n"
    "    env.reset(seed=0)\n"
    "    print(multiprocessing.current_process().pid, flush=True)\n"
    "    time.sleep(120)\n"
    "if __name__ == '__main__':\n"
    "    for method in ('fork', 'spawn'):\n"
    "        multiprocessing.get_context(method).Process(target=work).start()\n"
    "    time.sleep(120)\n"
)


def _read_pids(fd: int, count: int, seconds: float) -> list[int]:
    """The first ``count`` pids the parent prints on pipe ``fd``, or fewer if it goes quiet for
    ``seconds`` or ends (the raw descriptor: no buffer can hold a line back from ``select``)."""
    out = b""

    def whole_lines() -> list[bytes]:  # a pid cut in two by the pipe is not read yet
        return out[: out.rfind(b"\n") + 1].split()

    deadline = time.monotonic() + seconds
    while len(whole_lines()) < count:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([fd], [], [], left)[0]:
            break
        chunk = os.read(fd, 4096)
        if not chunk:  # the parent ended
            break
        out += chunk
    return [int(p) for p in whole_lines()]


@pytest.mark.parametrize("code", [VECTOR_PARENT, BUSY_PARENT], ids=["vector", "busy"])
def test_workers_exit_when_their_parent_is_killed(code, tmp_path):
    script = tmp_path / "parent.py"  # a file: spawn re-imports the main module
    script.write_text(code)
    env = {**os.environ, "PYTHONPATH": ROOT}
    with open(tmp_path / "stderr.txt", "w+") as stderr:
        parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                                  stderr=stderr, env=env)
        workers: list[int] = []
        try:
            workers = _read_pids(parent.stdout.fileno(), 2, seconds=180)
            stderr.seek(0)
            assert len(workers) == 2, f"the workers did not start: {stderr.read()[-3000:]}"
            assert all(_alive(p) for p in workers)
            parent.send_signal(signal.SIGKILL)
            parent.wait(10)
            deadline = time.monotonic() + 20
            while any(_alive(p) for p in workers) and time.monotonic() < deadline:
                time.sleep(0.2)
            left = [p for p in workers if _alive(p)]
            assert not left, f"workers {left} outlived their parent"
        finally:
            for p in workers:  # do not leave them behind even when the test fails
                if _alive(p):
                    os.kill(p, signal.SIGKILL)
            if parent.poll() is None:
                parent.kill()
                parent.wait(10)


@pytest.mark.parametrize("env_id", ["DRP/WalkerRun-v0", "DRP/Reach-v0"])
def test_a_pickled_or_copied_env_continues_identically(env_id):
    env = gym.make(env_id, image_size=32, num_points=4, patch_size=8)
    try:
        fresh = pickle.loads(pickle.dumps(env))  # before any reset
        fresh.close()
        env.reset(seed=3)
        rng = np.random.default_rng(0)
        space = env.action_space
        for _ in range(3):
            env.step(rng.uniform(space.low, space.high).astype(np.float32))
        twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
        try:
            for _ in range(3):
                action = rng.uniform(space.low, space.high).astype(np.float32)
                results = [e.step(action) for e in [env, *twins]]
                for other in results[1:]:
                    for key in results[0][0]:
                        np.testing.assert_array_equal(results[0][0][key], other[0][key])
                    assert other[1:4] == results[0][1:4]
            resets = [e.reset()[0]["pixels"] for e in [env, *twins]]  # the same seed stream
            np.testing.assert_array_equal(resets[0], resets[1])
            np.testing.assert_array_equal(resets[0], resets[2])
        finally:
            for twin in twins:
                twin.close()
    finally:
        env.close()


def test_using_a_closed_env_is_a_clear_error():
    env = gym.make("DRP/Reach-v0", image_size=32)
    env.reset(seed=0)
    env.close()
    env.close()  # closing twice is fine
    for call in (lambda: env.unwrapped.reset(seed=0), lambda: env.unwrapped.step([0, 0, 0, 0])):
        with pytest.raises(RuntimeError, match="closed"):
            call()


def test_human_render_mode_is_refused_at_make():
    with pytest.raises(ValueError, match="render_mode='human' is not supported"):
        gym.make("DRP/WalkerRun-v0", render_mode="human")


def test_record_video_writes_the_episode(tmp_path):
    env = gym.make("DRP/Reach-v0", render_mode="rgb_array", image_size=32, max_episode_steps=6)
    env = gym.wrappers.RecordVideo(env, str(tmp_path), episode_trigger=lambda episode: True)
    env.reset(seed=0)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def _render_in_child(conn, env_id: str) -> None:
    import gymnasium as gym

    try:
        env = gym.make(env_id)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        conn.send("rendered")
    except RuntimeError as err:
        conn.send(f"refused: {err}")


@pytest.mark.parametrize("env_id", ["DRP/Reach-v0", "DRP/WalkerRun-v0"])
def test_a_child_forked_after_rendering_refuses_instead_of_hanging(env_id):
    """EGL state does not survive a fork: a child forked after its parent rendered would block
    at its first render; it raises a clear error naming 'spawn' instead."""
    import multiprocessing

    parent_env = gym.make(env_id)
    parent_env.reset(seed=0)  # the parent renders
    ctx = multiprocessing.get_context("fork")
    here, there = ctx.Pipe()
    child = ctx.Process(target=_render_in_child, args=(there, env_id))
    child.start()
    try:
        assert here.poll(60), "the forked child hung"
        message = here.recv()
    finally:
        child.join(10)
        if child.is_alive():
            child.kill()
        parent_env.close()
    assert message.startswith("refused:") and "spawn" in message
