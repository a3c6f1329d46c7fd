"""ReplayBuffer: shapes, episode/env boundaries, memory, quantisation, save/load, wraparound."""

import numpy as np
import pytest
import torch
from gymnasium import spaces

from agents.run.replay import ReplayBuffer, dequantize_flow, quantize_flow


def obs_space(k: int = 16, p: int = 16, s: int = 64) -> spaces.Dict:
    """The observation contract of drp_envs.atomic.spec."""
    return spaces.Dict(
        {
            "pixels": spaces.Box(0, 255, (s, s, 3), np.uint8),
            "atomic_flow": spaces.Box(-float(s), float(s), (k, p, p, 2), np.float32),
            "atomic_coords": spaces.Box(0.0, 1.0, (k, 2), np.float32),
            "atomic_mask": spaces.Box(0.0, 1.0, (k,), np.float32),
        }
    )


def make_obs(rng: np.random.Generator, space: spaces.Dict, tag: int) -> dict:
    """A random observation whose pixels all equal ``tag % 256`` (to identify steps)."""
    k = space["atomic_mask"].shape[0]
    return {
        "pixels": np.full(space["pixels"].shape, tag % 256, np.uint8),
        "atomic_flow": rng.normal(0, 3, space["atomic_flow"].shape).astype(np.float32),
        "atomic_coords": rng.uniform(0, 1, (k, 2)).astype(np.float32),
        "atomic_mask": (rng.uniform(size=k) > 0.3).astype(np.float32),
    }


def fill(buffer: ReplayBuffer, steps: int, episode_len: int, env_index: int = 0, tag0: int = 0):
    rng = np.random.default_rng(env_index)
    space = buffer.observation_space
    for t in range(steps):
        first = t % episode_len == 0
        buffer.add(
            make_obs(rng, space, tag0 + t),
            np.zeros(buffer.action_dim) if first else rng.uniform(-1, 1, buffer.action_dim),
            0.0 if first else float(t),
            is_first=first,
            is_terminal=False,
            env_index=env_index,
        )


def test_sample_shapes_and_dtypes():
    space = obs_space(k=4, p=8, s=16)
    buf = ReplayBuffer(500, space, action_dim=3, seq_len=10, seed=0)
    fill(buf, 60, episode_len=25)
    assert len(buf) == 60
    batch = buf.sample(5)
    expected = {
        "pixels": (np.uint8, (5, 10, 16, 16, 3)),
        "atomic_flow": (np.float32, (5, 10, 4, 8, 8, 2)),
        "atomic_coords": (np.float32, (5, 10, 4, 2)),
        "atomic_mask": (np.bool_, (5, 10, 4)),
        "action": (np.float32, (5, 10, 3)),
        "reward": (np.float32, (5, 10)),
        "is_first": (np.bool_, (5, 10)),
        "is_terminal": (np.bool_, (5, 10)),
        "episode_step": (np.int32, (5, 10)),
    }
    assert set(batch) == set(expected)
    for key, (dtype, shape) in expected.items():
        assert batch[key].dtype == dtype, key
        assert batch[key].shape == shape, key
    coded = buf.sample(5, dequantize=False)
    assert coded["atomic_flow"].dtype == np.int8
    assert coded["atomic_flow_scale"].shape == (5, 10, 4)
    flow = dequantize_flow(torch.as_tensor(coded["atomic_flow"]),
                           torch.as_tensor(coded["atomic_flow_scale"]))
    assert flow.dtype == torch.float32 and flow.shape == (5, 10, 4, 8, 8, 2)


def test_sequences_are_consecutive_and_mark_episode_starts():
    space = obs_space(k=2, p=4, s=8)
    buf = ReplayBuffer(400, space, action_dim=2, seq_len=12, seed=1)
    fill(buf, 200, episode_len=30)
    batch = buf.sample(64)
    tags = batch["pixels"][:, :, 0, 0, 0].astype(int)
    assert np.all(np.diff(tags, axis=1) == 1)  # consecutive steps of one stream
    # is_first exactly where a new episode starts; reward and action are zero there.
    np.testing.assert_array_equal(batch["is_first"], tags % 30 == 0)
    assert np.all(batch["reward"][batch["is_first"]] == 0)
    assert np.all(batch["action"][batch["is_first"]] == 0)
    assert batch["is_first"][:, 1:].any()  # some sequences do cross a boundary


def test_sequences_never_mix_envs():
    space = obs_space(k=2, p=4, s=8)
    buf = ReplayBuffer(300, space, action_dim=2, seq_len=8, seed=2, num_envs=3)
    rng = np.random.default_rng(0)
    for t in range(150):  # interleaved steps of three envs; pixels carry the env index
        for env in range(3):
            obs = make_obs(rng, space, tag=100 * env)
            buf.add(obs, np.zeros(2), 0.0, t == 0, False, env_index=env)
    batch = buf.sample(128)
    envs = batch["pixels"][:, :, 0, 0, 0]
    assert np.all(envs == envs[:, :1])
    assert set(np.unique(envs[:, 0])) == {0, 100, 200}
    with pytest.raises(ValueError, match="env_index"):
        buf.add(make_obs(rng, space, 0), np.zeros(2), 0.0, False, False, env_index=3)


def test_bytes_per_transition_and_lazy_allocation():
    buf = ReplayBuffer(1_000_000, obs_space(), action_dim=6)
    assert buf.bytes_per_transition <= 24 * 1024
    assert buf.allocated_bytes == 0  # nothing committed before the first step
    fill(buf, 3, episode_len=10)
    assert 0 < buf.allocated_bytes < 100 * 1024**2


def test_flow_quantisation_error_is_small():
    rng = np.random.default_rng(0)
    flow = rng.normal(0, 5, (3, 16, 16, 16, 2)).astype(np.float32)
    flow[0, 2] = 0.0  # an all-zero patch stays exactly zero
    codes, scale = quantize_flow(flow)
    assert codes.dtype == np.int8 and scale.shape == (3, 16)
    back = dequantize_flow(codes, scale)
    bound = np.abs(flow).max(axis=(-3, -2, -1), keepdims=True) / 254 + 1e-6
    assert np.all(np.abs(back - flow) <= bound)
    assert np.all(back[0, 2] == 0)
    on_torch = dequantize_flow(torch.as_tensor(codes), torch.as_tensor(scale))
    np.testing.assert_allclose(on_torch.numpy(), back, rtol=1e-6)


def test_save_load_round_trip(tmp_path):
    space = obs_space(k=2, p=4, s=8)
    buf = ReplayBuffer(120, space, action_dim=2, seq_len=5, seed=3, num_envs=2, page_size=16)
    fill(buf, 70, episode_len=20, env_index=0)  # wraps env 0's ring of 60
    fill(buf, 9, episode_len=20, env_index=1, tag0=50)
    path = tmp_path / "replay.npz"
    buf.save(path)
    loaded = ReplayBuffer.load(path)
    assert len(loaded) == len(buf) == 69
    assert loaded.bytes_per_transition == buf.bytes_per_transition
    a, b = buf.sample(32), loaded.sample(32)  # same generator state -> same draws
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    buf.save(tmp_path / "replay_z.npz", compress=True)
    again = ReplayBuffer.load(tmp_path / "replay_z.npz")
    np.testing.assert_array_equal(again.sample(8)["pixels"], loaded.sample(8)["pixels"])
    with pytest.raises(ValueError, match="no replay file"):
        ReplayBuffer.load(tmp_path / "missing.npz")


def test_capacity_wraparound_keeps_latest_steps():
    space = obs_space(k=2, p=4, s=8)
    buf = ReplayBuffer(40, space, action_dim=1, seq_len=10, seed=4, page_size=16)
    fill(buf, 100, episode_len=1000)
    assert len(buf) == 40
    tags = buf.sample(200)["pixels"][:, :, 0, 0, 0].astype(int)
    assert tags.min() >= 60 and tags.max() == 99  # only the latest 40 steps remain
    assert np.all(np.diff(tags, axis=1) == 1)  # no window jumps across the write head


def test_bad_input_raises():
    space = obs_space(k=2, p=4, s=8)
    buf = ReplayBuffer(50, space, action_dim=2, seq_len=10)
    with pytest.raises(ValueError, match="cannot sample"):
        buf.sample(2)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="action"):
        buf.add(make_obs(rng, space, 0), np.zeros(3), 0.0, True, False)
    bad = make_obs(rng, space, 0)
    bad["pixels"] = bad["pixels"][:4]
    with pytest.raises(ValueError, match="pixels"):
        buf.add(bad, np.zeros(2), 0.0, True, False)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(15, space, action_dim=2, seq_len=10, num_envs=2)
