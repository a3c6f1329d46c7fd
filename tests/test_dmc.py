"""DMC Remastered environments: spaces, episodes, rewards, determinism and the seven factors."""

from __future__ import annotations

import cv2
import gymnasium as gym
import numpy as np
import pytest
from dm_control import suite

import drp_envs  # noqa: F401  (registers the DRP/* ids)
from drp_envs.dmc import FACTORS, DMCBackend, DMCRemasteredEnv, VisualRandomizer

SKY = -1  # segmentation id where nothing (the skybox) is drawn


def _actions(space: gym.spaces.Box, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(space.low, space.high, (n, *space.shape)).astype(np.float32)


@pytest.fixture(scope="module")
def walker() -> DMCBackend:
    backend = DMCBackend("walker", "run")
    yield backend
    backend.close()


def test_spaces_and_dtypes() -> None:
    env = gym.make("DRP/WalkerRun-v0", num_points=8, patch_size=8)
    try:
        assert isinstance(env.unwrapped, DMCRemasteredEnv)
        space = env.action_space
        assert space.dtype == np.float32 and space.shape == (6,)
        np.testing.assert_array_equal(space.low, -1.0)
        np.testing.assert_array_equal(space.high, 1.0)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert obs["pixels"].dtype == np.uint8 and obs["pixels"].shape == (64, 64, 3)
        assert obs["atomic_flow"].shape == (8, 8, 8, 2)
        assert set(info["visual"]) == set(FACTORS)
        obs, reward, terminated, truncated, _ = env.step(space.sample())
        assert env.observation_space.contains(obs)
        assert isinstance(reward, float) and 0.0 <= reward <= 2.0
        assert not terminated and not truncated
        assert env.unwrapped.foreground.dtype == bool
    finally:
        env.close()


def test_episode_is_500_agent_steps_then_truncates(walker: DMCBackend) -> None:
    assert walker.episode_steps == 500 and walker.render_fps == pytest.approx(20.0)
    walker.reset(0)
    action = np.zeros(6, np.float32)
    for t in range(500):
        _, _, _, terminated, truncated, _ = walker.step(action)
        assert not terminated
        assert truncated == (t == 499)
    with pytest.raises(RuntimeError):
        walker.step(action)


def test_reward_is_summed_over_the_repeat(walker: DMCBackend) -> None:
    seed, actions = 7, _actions(walker.action_space, 10)
    reference = suite.load("walker", "run", task_kwargs={"random": seed})
    reference.reset()
    walker.reset(seed)
    for action in actions:
        expected = sum(reference.step(action).reward for _ in range(2))
        _, _, reward, _, _, _ = walker.step(action)
        assert reward == pytest.approx(expected, rel=1e-9, abs=1e-12)
    np.testing.assert_array_equal(walker.physics.data.qpos, reference.physics.data.qpos)


def _rollout(backend: DMCBackend, seed: int, actions: np.ndarray) -> np.ndarray:
    frame, _, _ = backend.reset(seed)
    frames = [frame]
    for action in actions:
        frames.append(backend.step(action)[0])
    return np.stack(frames)


def test_reset_seed_reproduces_the_episode(walker: DMCBackend) -> None:
    actions = _actions(walker.action_space, 6)
    first = _rollout(walker, 3, actions)
    _rollout(walker, 4, actions)  # another episode in between changes the model's look
    again = _rollout(walker, 3, actions)
    other = _rollout(walker, 4, actions)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], other[0])


def test_env_reset_seed_reproduces_observations() -> None:
    env = DMCRemasteredEnv("cheetah", "run", num_points=8, patch_size=8)
    try:
        actions = _actions(env.action_space, 4, seed=1)
        runs = []
        for _ in range(2):
            obs, _ = env.reset(seed=11)
            steps = [obs] + [env.step(a)[0] for a in actions]
            runs.append(steps)
        for a, b in zip(*runs, strict=True):
            for key in a:
                np.testing.assert_array_equal(a[key], b[key])
    finally:
        env.close()


@pytest.mark.parametrize("factor", FACTORS)
def test_each_factor_changes_the_first_frame(factor: str) -> None:
    # Walker has no target object (shown on reacher), and starts in the air, too high above the
    # floor for a reflection to be in view (shown on cheetah, which starts on the floor).
    domain, task = {"target": ("reacher", "easy"), "reflectance": ("cheetah", "run")}.get(
        factor, ("walker", "run")
    )
    plain = DMCBackend(domain, task, vary=None)
    varied = DMCBackend(domain, task, vary=[factor])
    try:
        base = plain.reset(5)[0]
        changed = varied.reset(5)[0]
        assert varied.vary == (factor,)
        assert not np.array_equal(base, changed)
        # The same backend with the factor off again looks like the plain one.
        varied.randomizer.vary = ()
        np.testing.assert_array_equal(varied.reset(5)[0], base)
    finally:
        plain.close()
        varied.close()


def test_target_factor_is_a_no_op_without_targets(walker: DMCBackend) -> None:
    assert walker.randomizer.parts.target_groups == ()
    plain = DMCBackend("walker", "run", vary=None)
    target_only = DMCBackend("walker", "run", vary=["target"])
    try:
        np.testing.assert_array_equal(plain.reset(2)[0], target_only.reset(2)[0])
    finally:
        plain.close()
        target_only.close()


def _sky_pixels(backend: DMCBackend, seed: int) -> tuple[np.ndarray, np.ndarray]:
    frame, _, _ = backend.reset(seed)
    return frame, backend.segmentation() == SKY


def test_disabled_factors_leave_their_pixels_alone() -> None:
    fixed_sky = DMCBackend("walker", "run", vary=["body", "floor", "reflectance"])
    moving_sky = DMCBackend("walker", "run", vary=["background"])
    try:
        (f1, s1), (f2, s2) = _sky_pixels(fixed_sky, 1), _sky_pixels(fixed_sky, 2)
        sky = s1 & s2
        assert sky.mean() > 0.2
        np.testing.assert_array_equal(f1[sky], f2[sky])
        assert not np.array_equal(f1[~sky], f2[~sky])  # the body and floor did change
        (g1, t1), (g2, t2) = _sky_pixels(moving_sky, 1), _sky_pixels(moving_sky, 2)
        assert not np.array_equal(g1[t1 & t2], g2[t1 & t2])
    finally:
        fixed_sky.close()
        moving_sky.close()


def test_hopper_keeps_its_camera_fixed_by_default() -> None:
    hopper = DMCBackend("hopper", "stand")
    try:
        assert "camera" not in hopper.vary and len(hopper.vary) == len(FACTORS) - 1
        model = hopper.physics.model
        poses = []
        for seed in (0, 1):
            hopper.reset(seed)
            poses.append((model.cam_pos0.copy(), model.cam_mat0.copy(), model.cam_fovy.copy()))
        for a, b in zip(*poses, strict=True):
            np.testing.assert_array_equal(a, b)
        hopper.randomizer.vary = FACTORS  # explicitly asked for, the camera moves
        hopper.reset(0)
        assert not np.array_equal(model.cam_pos0, poses[0][0])
    finally:
        hopper.close()


def test_user_textures_dir(tmp_path) -> None:
    colours = [(250, 20, 20), (20, 250, 20), (20, 20, 250)]
    for i, rgb in enumerate(colours):
        image = np.zeros((40, 30, 3), np.uint8) + np.array(rgb[::-1], np.uint8)  # BGR on disk
        cv2.imwrite(str(tmp_path / f"tex{i}.png"), image)
    backend = DMCBackend("walker", "run", vary=["background"], textures_dir=tmp_path)
    try:
        frame, sky = _sky_pixels(backend, 0)
        pixels = frame[sky].astype(int)
        distance = [np.abs(pixels - np.array(rgb)).max(axis=1) for rgb in colours]
        assert np.min(distance, axis=0).max() <= 3  # every sky pixel shows one of the images
        assert backend.reset(0)[2]["visual"]["background"]["textures"][0].startswith("image:")
    finally:
        backend.close()


def test_bad_textures_dir_raises(tmp_path) -> None:
    with pytest.raises(ValueError, match="no readable image"):
        DMCBackend("walker", "run", textures_dir=tmp_path)
    with pytest.raises(ValueError, match="not an existing folder"):
        DMCBackend("walker", "run", textures_dir=tmp_path / "missing")


def test_unknown_names_raise() -> None:
    with pytest.raises(ValueError, match="valid factors"):
        DMCBackend("walker", "run", vary=["body", "sky"])
    with pytest.raises(ValueError, match="walker/run"):
        DMCRemasteredEnv("walker", "fly")
    with pytest.raises(ValueError, match="valid tasks"):
        gym.make("DRP/WalkerRun-v0", domain="robot")


def test_foreground_mask_covers_the_agent() -> None:
    plain = DMCBackend("walker", "run", vary=None)
    body = DMCBackend("walker", "run", vary=["body"])
    try:
        frame, mask, _ = plain.reset(9)
        recoloured, mask_again, _ = body.reset(9)
        np.testing.assert_array_equal(mask, mask_again)  # colour does not move the agent
        assert 0.01 < mask.mean() < 0.5
        changed = np.any(frame != recoloured, axis=-1)
        assert changed[mask].mean() > 0.9  # the agent's pixels are the recoloured ones
        assert mask[changed].mean() > 0.5  # and most recoloured pixels are in the mask
        assert np.isin(body.segmentation()[mask], body.randomizer.foreground_geoms).all()
    finally:
        plain.close()
        body.close()


def test_randomizer_draws_are_independent_per_factor(walker: DMCBackend) -> None:
    randomizer = VisualRandomizer(walker.physics, vary=["body", "light"])
    alone = VisualRandomizer(walker.physics, vary=["body"])
    assert randomizer.apply(4)["body"] == alone.apply(4)["body"]
    assert randomizer.apply(4)["body"] != randomizer.apply(5)["body"]


@pytest.mark.parametrize(
    "domain, task", [("walker", "run"), ("hopper", "stand"), ("cheetah", "run")]
)
def test_depth_foreground_equals_the_segmentation_pass(domain: str, task: str) -> None:
    backend = DMCBackend(domain, task)
    try:
        assert backend.foreground_mode == "depth"  # "auto" picks it for these scenes
        _, mask, _ = backend.reset(3)
        mismatched = foreground = 0
        for action in _actions(backend.action_space, 30, seed=2):
            reference = backend.segmentation_mask()
            mismatched += int((mask != reference).sum())
            foreground += int(reference.sum())
            assert (mask != reference).sum() <= 4  # grazing contacts can flip a pixel or two
            _, mask, *_ = backend.step(action)
        assert foreground > 0 and mismatched <= 1e-3 * foreground
    finally:
        backend.close()


def test_foreground_mode_errors() -> None:
    with pytest.raises(ValueError, match="foreground must be one of"):
        DMCBackend("walker", "run", foreground="flow")
    with pytest.raises(ValueError, match="use 'segmentation'"):
        DMCBackend("reacher", "easy", foreground="depth")  # its arena has non-plane scenery
    reacher = DMCBackend("reacher", "easy")
    try:
        assert reacher.foreground_mode == "segmentation"
        _, mask, _ = reacher.reset(0)
        assert np.isin(reacher.segmentation()[mask], reacher.randomizer.foreground_geoms).all()
        assert mask.any()
    finally:
        reacher.close()
