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


def _read_video(path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    ok, frame = cap.read()
    while ok:
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        ok, frame = cap.read()
    cap.release()
    return frames


def test_preview_writes_the_resets_and_the_episode_with_its_keypoints(tmp_path):
    """first_frames.png tiles the resets' first frames; episode.mp4 has one picture per step,
    each the frame o_{t-1} with the step's valid keypoints drawn where its tokens say."""
    import cv2

    from drp_envs.atomic import draw_keypoints

    kwargs = dict(image_size=32, num_points=4, patch_size=8)
    paths = write_preview("DRP/Reach-v0", tmp_path / "mw", num_resets=3, episode_steps=4,
                          progress=False, **kwargs)
    assert paths.first_frames.name == "first_frames.png" and paths.episode.suffix == ".mp4"
    env = gym.make("DRP/Reach-v0", **kwargs)
    try:
        firsts = [env.reset(seed=0 if i == 0 else None)[0]["pixels"] for i in range(3)]
        obs, _ = env.reset(seed=0)
        env.action_space.seed(0)
        steps = [(obs["pixels"], obs)]
        for _ in range(4):
            prev = steps[-1][1]["pixels"]
            obs, *_ = env.step(env.action_space.sample())
            steps.append((prev, obs))
    finally:
        env.close()
    grid = cv2.cvtColor(cv2.imread(str(paths.first_frames)), cv2.COLOR_BGR2RGB)
    scale, tile = 8, 256  # 32 px frames upscaled to 256, 2 x 2 tiles with 2 px borders
    assert grid.shape == (2 * (tile + 2) + 2, 2 * (tile + 2) + 2, 3)
    for i, frame in enumerate(firsts):
        r, c = divmod(i, 2)
        y, x = 2 + r * (tile + 2), 2 + c * (tile + 2)
        np.testing.assert_array_equal(grid[y:y + tile, x:x + tile],
                                      np.kron(frame, np.ones((scale, scale, 1), np.uint8)))
    keys = ("atomic_flow", "atomic_coords", "atomic_mask")
    pictures = [draw_keypoints(prev, {k: o[k] for k in keys}, scale=scale) for prev, o in steps]
    video = _read_video(paths.episode)
    assert len(video) == 5 and video[0].shape == (256, 256, 3)
    for i, frame in enumerate(video):  # the decoded frame is its own picture (mp4 is lossy)
        errors = [np.abs(frame.astype(int) - p.astype(int)).mean() for p in pictures]
        assert int(np.argmin(errors)) == i and errors[i] < 4.0
    drawn = 0
    for (prev, o), picture in zip(steps, pictures, strict=True):  # dots where the tokens say
        plain = np.kron(prev, np.ones((scale, scale, 1), np.uint8))
        for k in np.flatnonzero(o["atomic_mask"] > 0):
            x, y = ((o["atomic_coords"][k] * 31 + 0.5) * scale).round().astype(int)
            assert not np.array_equal(picture[y, x], plain[y, x])
            drawn += 1
    assert drawn > 0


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
    assert "file, not a folder" in capsys.readouterr().err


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
