"""A process that leaves DRP environments open exits without tracebacks: a DMC env (rendering
through dm_control) and a Meta-World env (through MuJoCo's EGL module) in one process, in
either order, are closed before the EGL display is terminated (drp_envs/rendering.py)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Each env is made, reset and stepped before the next is made (so the second library is
# imported or makes its first context after the first env rendered); neither is closed.
SCRIPT = """
import sys
import gymnasium as gym
import drp_envs

ids = {"dmc": "DRP/WalkerRun-v0", "metaworld": "DRP/Reach-v0"}
envs = []
for name in sys.argv[1:]:
    envs.append(gym.make(ids[name]))
    envs[-1].reset(seed=0)
    envs[-1].step(envs[-1].action_space.sample())
assert "torch" not in sys.modules  # drp_envs imports no torch
print("ran")
"""


@pytest.mark.parametrize("order", [("dmc", "metaworld"), ("metaworld", "dmc")])
def test_envs_left_open_exit_without_tracebacks(order):
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", SCRIPT, *order], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "ran", done.stderr
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr, done.stderr


BARE = """
from drp_envs.dmc import DMCBackend
from drp_envs.metaworld import MetaWorldBackend

meta = MetaWorldBackend("reach-v3")
meta.reset(0)
dmc = DMCBackend("walker", "run")
dmc.reset(0)
print("ran")
"""


def test_bare_backends_left_open_exit_without_tracebacks():
    """The corpus renders through the backends themselves, with no env around them."""
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", BARE], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "ran", done.stderr
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr, done.stderr
