"""Meta-World backend and env: spaces, upright frames, reproducible resets, foreground, actions,
and Meta-World's own scripted policies succeeding through the wrapper."""

import time

import mujoco
import numpy as np
import pytest
from metaworld.policies import ENV_POLICY_MAP

from drp_envs.metaworld import MetaWorldBackend, MetaWorldEnv, metaworld_task_names
from drp_envs.metaworld import backend as mw_backend
from drp_envs.metaworld.backend import EPISODE_STEPS
from drp_envs.registration import METAWORLD_TASKS

HAND_BODIES = ("hand", "rightclaw", "leftclaw", "rightpad", "leftpad")


@pytest.fixture(scope="module")
def reach_env():
    env = MetaWorldEnv(task="reach-v3")
    yield env
    env.close()


@pytest.fixture(scope="module")
def drawer_backend():
    backend = MetaWorldBackend("drawer-open-v3")
    yield backend
    backend.close()


def _geoms_of_bodies(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    bodies = [model.body(name).id for name in names]
    return np.flatnonzero(np.isin(model.geom_bodyid, bodies))


def _centroid_row(seg: np.ndarray, geoms: np.ndarray) -> float:
    rows, _ = np.nonzero(np.isin(seg, geoms))
    assert rows.size > 0, "the geoms are not visible"
    return float(rows.mean())


def test_task_names_cover_the_paper_tasks():
    names = metaworld_task_names()
    assert set(METAWORLD_TASKS.values()) <= set(names)
    assert "pick-place-v3" in names and names == sorted(names)


def test_spaces_and_dtypes(reach_env):
    env = reach_env
    assert env.action_space.shape == (4,) and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space
    assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
    assert obs["atomic_flow"].shape == (16, 16, 16, 2) and obs["atomic_flow"].dtype == np.float32
    assert info["state"].shape == (39,)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in env.observation_space
    assert isinstance(reward, float) and 0.0 <= reward <= 10.0
    assert terminated is False and truncated is False
    assert isinstance(info["success"], float) and info["success"] in (0.0, 1.0)


def test_frames_are_upright(drawer_backend):
    """The table lies in the lower half; raising the hand moves it up the image, lowering it
    moves it down (a vertically flipped frame fails both)."""
    backend = drawer_backend
    backend.reset(seed=0)
    model = backend.model
    seg = backend.segmentation()
    size = seg.shape[0]
    assert _centroid_row(seg, _geoms_of_bodies(model, ("tablelink",))) > size / 2
    hand = _geoms_of_bodies(model, HAND_BODIES)
    start = _centroid_row(seg, hand)
    for _ in range(15):
        backend.step(np.array([0, 0, 1, 0], np.float32))
    raised = _centroid_row(backend.segmentation(), hand)
    for _ in range(30):
        backend.step(np.array([0, 0, -1, 0], np.float32))
    lowered = _centroid_row(backend.segmentation(), hand)
    assert raised < start - 1 and lowered > raised + 2


def test_foreground_is_robot_and_moving_objects(drawer_backend):
    backend = drawer_backend
    _, fg, _ = backend.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(10):
        _, fg, *_ = backend.step(rng.uniform(-1, 1, 4).astype(np.float32))
    assert fg.dtype == bool and fg.shape == (64, 64)
    seg = backend.segmentation()
    truth = np.isin(seg, backend.foreground_geoms)
    assert (fg & truth).sum() / (fg | truth).sum() > 0.9  # depth mask vs segmentation, 64 px
    model = backend.model
    for fixed in ("tablelink", "RetainingWall"):
        assert not fg[np.isin(seg, _geoms_of_bodies(model, (fixed,)))].any()
    drawer = _geoms_of_bodies(model, ("drawer_link",))
    assert fg[np.isin(seg, drawer)].mean() > 0.7  # its front is flush with the fixed case
    assert np.isin(_geoms_of_bodies(model, HAND_BODIES), backend.foreground_geoms).any()


@pytest.mark.parametrize("task", ["reach-v3", "drawer-open-v3", "box-close-v3", "pick-place-v3"])
def test_reset_seed_reproduces_goal_objects_and_frames(task):
    backend = MetaWorldBackend(task)
    try:
        frame_a, fg_a, info_a = backend.reset(seed=7)
        goal_a = backend.goal
        step_a = backend.step(np.full(4, 0.5, np.float32))
        frame_b, _, info_b = backend.reset(seed=8)
        goal_b = backend.goal
        frame_c, fg_c, info_c = backend.reset(seed=7)
        step_c = backend.step(np.full(4, 0.5, np.float32))
        np.testing.assert_array_equal(goal_a, backend.goal)
        np.testing.assert_array_equal(info_a["state"], info_c["state"])  # hand, objects, goal
        np.testing.assert_array_equal(frame_a, frame_c)
        np.testing.assert_array_equal(fg_a, fg_c)
        np.testing.assert_array_equal(step_a[0], step_c[0])
        assert step_a[2] == step_c[2]
        assert not np.allclose(goal_a, goal_b)
        assert not np.array_equal(info_a["state"], info_b["state"])
        assert not np.array_equal(frame_a, frame_b)
    finally:
        backend.close()


def test_env_reset_sequence_is_reproducible(reach_env):
    env = reach_env
    first = [env.reset(seed=3)[1]["state"]] + [env.reset()[1]["state"] for _ in range(2)]
    again = [env.reset(seed=3)[1]["state"]] + [env.reset()[1]["state"] for _ in range(2)]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0][-3:], first[1][-3:])  # successive resets: new goals


def test_out_of_bound_actions_are_clipped(reach_env):
    env = reach_env
    env.reset(seed=5)
    clipped = env.step(np.array([5.0, -3.0, 2.0, 9.0]))[4]["state"]
    env.reset(seed=5)
    bounded = env.step(np.array([1.0, -1.0, 1.0, 1.0]))[4]["state"]
    np.testing.assert_array_equal(clipped, bounded)


@pytest.mark.parametrize(
    "action", [np.zeros(3), np.zeros((2, 4)), np.array([0, np.nan, 0, 0]), [np.inf, 0, 0, 0]]
)
def test_bad_actions_raise(reach_env, action):
    reach_env.reset(seed=0)
    with pytest.raises(ValueError, match="Box"):
        reach_env.step(action)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="reach-v3") as err:
        MetaWorldEnv(task="reach-v2")
    assert "pick-place-v3" in str(err.value)
    with pytest.raises(ValueError, match="corner2"):
        MetaWorldBackend("reach-v3", camera="nope")
    with pytest.raises(ValueError, match="image_size"):
        MetaWorldBackend("reach-v3", image_size=4096)
    with pytest.raises(ValueError, match="render_mode"):
        MetaWorldEnv(render_mode="human")


def test_episode_truncates_at_500_and_success_does_not_end_it():
    backend = MetaWorldBackend("reach-v3", image_size=16)
    try:
        _, _, info = backend.reset(seed=0)
        policy = ENV_POLICY_MAP["reach-v3"]()
        state, succeeded = info["state"], False
        for t in range(1, EPISODE_STEPS + 1):
            _, _, _, terminated, truncated, info = backend.step(policy.get_action(state))
            state, succeeded = info["state"], succeeded or info["success"] == 1.0
            assert terminated is False
            assert truncated is (t == EPISODE_STEPS)
        assert succeeded
        with pytest.raises(RuntimeError, match="reset"):
            backend.step(np.zeros(4, np.float32))
    finally:
        backend.close()


@pytest.mark.parametrize("task", sorted(METAWORLD_TASKS.values()))
def test_scripted_policy_succeeds_through_the_env(task):
    """Meta-World's own expert, fed the raw state from info["state"], solves each paper task."""
    env = MetaWorldEnv(task=task, image_size=32, num_points=4, patch_size=8)
    try:
        policy = ENV_POLICY_MAP[task]()
        _, info = env.reset(seed=0)
        for _ in range(EPISODE_STEPS):
            _, reward, terminated, truncated, info = env.step(policy.get_action(info["state"]))
            assert 0.0 <= reward <= 10.0 and not terminated
            if info["success"] == 1.0:
                break
        assert info["success"] == 1.0
    finally:
        env.close()


RESET_SEEDS = 20
RESET_SECONDS = 10.0  # for all seeds of one task (~2 s on two busy cores): bounded, not fast


@pytest.mark.timeout(60)  # a reset that loops forever fails here instead of hanging the suite
@pytest.mark.parametrize("task", metaworld_task_names())
def test_every_task_resets_over_many_seeds(task):
    """Tasks that reject a random vector too close to the goal (box-close rejects ~64% of them)
    get a fresh one each time: every seed resets, in bounded time, to a distinct episode."""
    backend = MetaWorldBackend(task, image_size=16)
    try:
        start = time.perf_counter()
        states = [backend.reset(seed)[2]["state"] for seed in range(RESET_SEEDS)]
        assert time.perf_counter() - start < RESET_SECONDS
        assert len({state.tobytes() for state in states}) > RESET_SEEDS // 2
    finally:
        backend.close()


def test_a_task_that_rejects_every_vector_raises(monkeypatch):
    """With the bound at two draws a reset (one a placement, two placements a reset), every
    rejection exceeds it: the reset raises a clear error instead of looping, and the backend
    still gives the seed's own episode afterwards."""
    task = "box-close-v3"
    fresh = MetaWorldBackend(task, image_size=16)
    expected = {seed: fresh.reset(seed)[2]["state"] for seed in range(12)}
    fresh.close()
    monkeypatch.setattr(mw_backend, "MAX_VECTOR_DRAWS", 2)
    backend = MetaWorldBackend(task, image_size=16)
    try:
        failed = []
        for seed in range(12):
            try:
                backend.reset(seed)
            except RuntimeError as err:
                assert "box-close-v3" in str(err) and f"seed={seed}" in str(err)
                assert "rejected every one" in str(err)
                failed.append(seed)
        assert 0 < len(failed) < 12
        with pytest.raises(RuntimeError, match="reset"):
            backend.step(np.zeros(4, np.float32))  # no episode after a failed reset
        monkeypatch.setattr(mw_backend, "MAX_VECTOR_DRAWS", 1000)
        for seed in failed:
            np.testing.assert_array_equal(backend.reset(seed)[2]["state"], expected[seed])
    finally:
        backend.close()
