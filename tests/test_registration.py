"""Every registered DRP id: registration paths, Gymnasium and SB3 checkers, vector envs, kwargs,
error messages, and the preview command."""

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import drp_envs
from drp_envs.cli import main as cli_main
from drp_envs.dmc import DMCRemasteredEnv
from drp_envs.metaworld import MetaWorldEnv
from drp_envs.preview import write_preview

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _fresh_python(code: str) -> str:
    """Run ``code`` in a new interpreter (nothing imported beforehand); return its stdout."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [ROOT, env.get("PYTHONPATH")]))
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=240
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_import_registers_every_id():
    assert len(drp_envs.ENV_IDS) == 9
    for env_id in drp_envs.ENV_IDS:
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == 500
        assert spec.entry_point in (
            "drp_envs.dmc:DMCRemasteredEnv",
            "drp_envs.metaworld:MetaWorldEnv",
        )
    gym.register_envs(drp_envs)  # the idiom linters accept for an import kept for registration
    drp_envs.register_envs()  # idempotent


def test_module_prefixed_id_works_in_a_fresh_interpreter():
    out = _fresh_python(
        "import gymnasium as gym\n"
        "env = gym.make('drp_envs:DRP/WalkerRun-v0')\n"
        "obs, _ = env.reset(seed=0)\n"
        "print(obs['pixels'].shape)\n"
        "env.close()\n"
    )
    assert "(64, 64, 3)" in out


def test_importing_agents_registers_the_ids():
    out = _fresh_python(
        "import gymnasium as gym, agents\n"
        "ids = [i for i in gym.registry if i.startswith('DRP/')]\n"
        "print(','.join(sorted(ids)))\n"
    )
    expected = sorted(drp_envs.ENV_IDS + drp_envs.registration.GENERIC_IDS)
    assert out.strip().splitlines()[-1] == ",".join(expected)


@pytest.mark.parametrize("env_id", drp_envs.ENV_IDS)
def test_gymnasium_and_sb3_checkers_pass(env_id):
    env = gym.make(env_id, render_mode="rgb_array", num_points=4, patch_size=8)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # SB3 advises flattening [K, P, P, 2]: not an error
            check_env(env.unwrapped)  # render check included
            sb3_check_env(env)
        frame = env.unwrapped.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ["DRP/WalkerRun-v0", "DRP/DrawerOpen-v0"])
def test_async_vector_env_steps(env_id):
    envs = gym.make_vec(
        env_id, num_envs=2, vectorization_mode="async", vector_kwargs={"context": "spawn"},
        image_size=32,
    )  # (the default context, fork, is tested in test_env_conventions.py)
    try:
        obs, _ = envs.reset(seed=0)
        assert obs["pixels"].shape == (2, 32, 32, 3)
        assert not np.array_equal(obs["pixels"][0], obs["pixels"][1])  # seeds 0 and 1
        for _ in range(3):
            obs, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
        assert obs["atomic_flow"].shape == (2, 16, 16, 16, 2)
        assert reward.shape == (2,) and terminated.shape == (2,)
    finally:
        envs.close()


@pytest.mark.parametrize("env_id", ["DRP/HopperStand-v0", "DRP/LeverPull-v0"])
def test_kwargs_change_shapes(env_id):
    env = gym.make(env_id, num_points=5, patch_size=6, image_size=40)
    try:
        space = env.observation_space
        assert space["pixels"].shape == (40, 40, 3)
        assert space["atomic_flow"].shape == (5, 6, 6, 2)
        assert space["atomic_coords"].shape == (5, 2) and space["atomic_mask"].shape == (5,)
        env.reset(seed=0)
        obs = env.step(env.action_space.sample())[0]
        assert obs in space
    finally:
        env.close()


def test_unknown_tasks_list_the_valid_ones():
    with pytest.raises(ValueError, match="drawer-open-v3"):
        MetaWorldEnv(task="drawer-opne-v3")
    with pytest.raises(ValueError, match="walker/run"):
        DMCRemasteredEnv(domain="walker", task="sprint")


def test_preview_writes_png_and_mp4(tmp_path):
    paths = write_preview(
        "DRP/Reach-v0", tmp_path / "mw", num_resets=3, episode_steps=4, progress=False,
        image_size=32, num_points=4, patch_size=8,
    )
    for path in paths:
        assert path.exists() and path.stat().st_size > 0
    assert paths.first_frames.name == "first_frames.png" and paths.episode.suffix == ".mp4"


def test_preview_command(tmp_path, capsys):
    code = cli_main(
        ["preview", "--env", "DRP/WalkerRun-v0", "--out", str(tmp_path), "--resets", "2",
         "--steps", "3", "--seed", "1"]
    )
    assert code == 0
    printed = capsys.readouterr().out
    for name in ("first_frames.png", "episode.mp4"):
        assert (tmp_path / name).stat().st_size > 0
        assert str(tmp_path / name) in printed
    assert cli_main(["preview", "--env", "DRP/Nope-v0", "--out", str(tmp_path)]) == 2


def test_preview_of_a_non_drp_env_or_into_a_file_is_one_line_exit_2(tmp_path, capsys):
    assert cli_main(["preview", "--env", "CartPole-v1", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "CartPole-v1 is not a DRP environment" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p").exists()
    (tmp_path / "file").write_text("x")
    assert cli_main(["preview", "--env", "DRP/Reach-v0", "--out", str(tmp_path / "file")]) == 2
    assert "existing file" in capsys.readouterr().err


@pytest.mark.parametrize(
    "env_id, kwargs, action_dim",
    [("DRP/DMC-v0", {"domain": "finger", "task": "spin"}, 2),
     ("DRP/MetaWorld-v0", {"task": "pick-place-v3"}, 4)],
)
def test_generic_ids_make_any_task(env_id, kwargs, action_dim):
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=0)
    assert env.action_space.shape == (action_dim,)
    assert obs["pixels"].shape == (64, 64, 3) and obs["atomic_flow"].shape == (16, 16, 16, 2)
    env.close()


def test_global_flow_mode_gives_one_token():
    env = gym.make("DRP/Reach-v0", atomic_mode="global")
    env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    assert obs["atomic_flow"].shape == (1, 16, 16, 2) and obs["atomic_mask"].tolist() == [1.0]
    assert env.observation_space["atomic_flow"].shape == (1, 16, 16, 2)
    env.close()
