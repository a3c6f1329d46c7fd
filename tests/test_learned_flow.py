"""The learned flow: network, training, ONNX export, the torch-free runtime and the switch."""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch

import drp_envs  # noqa: F401  (registers the DRP ids)
from drp_envs.atomic import AtomicActionExtractor, AtomicConfig, DISFlow, extract_clip
from drp_envs.atomic.learned_flow import WEIGHTS, LearnedFlow
from drp_envs.ground_truth import CameraView, SceneGeometry
from drp_models.flow.data import PairSet, pair_validity, source_pairs, training_sources
from drp_models.flow.export import export_onnx
from drp_models.flow.net import FlowNet, FlowNetConfig
from drp_models.flow.train import TrainConfig, augment, sequence_loss, train

S = 64
TINY = FlowNetConfig(
    width=8, feature_dim=8, hidden_dim=8, context_dim=4, levels=2, radius=2, iterations=2
)


def moving_square(n: int, seed: int = 0) -> PairSet:
    """A textured square shifted by a whole-pixel (dx, dy) over a static textured background:
    exact flow both ways, the background the square covers in the other frame invalid."""
    rng = np.random.default_rng(seed)
    frames = np.empty((n, 2, S, S, 3), np.uint8)
    fg = np.zeros((n, 2, S, S), bool)
    flow = np.zeros((n, 2, S, S, 2), np.float16)
    valid = np.ones((n, 2, S, S), bool)
    for i in range(n):
        background = rng.integers(0, 256, (S, S, 3), dtype=np.uint8)
        square = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
        x, y = rng.integers(16, 32, 2)
        dx, dy = rng.integers(-3, 4, 2)
        for j, (ox, oy) in enumerate(((x, y), (x + dx, y + dy))):
            frames[i, j] = background
            frames[i, j, oy : oy + 16, ox : ox + 16] = square
            fg[i, j, oy : oy + 16, ox : ox + 16] = True
        flow[i, 0][fg[i, 0]] = (dx, dy)
        flow[i, 1][fg[i, 1]] = (-dx, -dy)
        valid[i, 0] = fg[i, 0] | ~fg[i, 1]
        valid[i, 1] = fg[i, 1] | ~fg[i, 0]
    return PairSet(frames, fg, flow, valid, np.ones(n, np.int16))


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory):
    torch.manual_seed(0)
    net = FlowNet(TINY).eval()
    return net, export_onnx(net, tmp_path_factory.mktemp("flow") / "tiny.onnx")


def test_training_steps_lower_the_loss():
    torch.manual_seed(0)
    net = FlowNet(TINY)
    pairs = moving_square(4)
    batch = augment(pairs, np.arange(4), np.random.default_rng(0), blank_p=0.0)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(6):
        loss = sequence_loss(net(batch["frames"][:, 0], batch["frames"][:, 1]), batch, 0.8, 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.9 * losses[0]


def test_train_resumes_and_writes_its_run_folder(tmp_path):
    pairs, val = moving_square(6), moving_square(2, seed=1)
    cfg = TrainConfig(steps=2, batch_size=2, warmup=1)
    first = train(tmp_path, pairs, val, TINY, cfg, save_every=1, val_every=100, progress=False)
    assert first["step"] == [1, 2]
    assert {"checkpoint.pt", "loss.png", "history.json"} <= {p.name for p in tmp_path.iterdir()}
    again = train(tmp_path, pairs, val, None, TrainConfig(steps=3), progress=False)
    assert again["step"] == [1, 2, 3]
    assert again["net"] == TINY.to_dict()  # the run's own network, not the default
    assert again["val"][-1]["step"] == 3
    assert np.isfinite(again["val"][-1]["raw_median"])


def test_augment_keeps_flow_consistent_with_the_frames():
    pairs = moving_square(8)
    batch = augment(pairs, np.arange(8), np.random.default_rng(3), blank_p=0.5)
    frames, flow, valid = batch["frames"].numpy(), batch["flow"].numpy(), batch["valid"].numpy()
    for i in range(8):
        ys, xs = np.nonzero(valid[i] & batch["fg"].numpy()[i])
        dx, dy = flow[i, :, ys, xs].T
        x2, y2 = (xs + dx).astype(int), (ys + dy).astype(int)
        # Same colour at the flow's end, up to the jitter's noise (gain is shared by the pair).
        diff = frames[i, 0][:, ys, xs] - frames[i, 1][:, y2, x2]
        assert np.median(np.abs(diff)) < 8


@pytest.mark.parametrize("runtime", ["onnxruntime", "opencv"])
def test_onnx_export_matches_the_torch_forward(tiny_onnx, runtime):
    net, path = tiny_onnx
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (3, S, S, 3), dtype=np.uint8)
    b = np.roll(a, 2, axis=2)
    flow = LearnedFlow(path, runtime=runtime).batch(a, b)
    with torch.no_grad():
        ta = torch.from_numpy(a).permute(0, 3, 1, 2).float()
        tb = torch.from_numpy(b).permute(0, 3, 1, 2).float()
        ref = net(ta, tb, every=False)[-1].permute(0, 2, 3, 1).numpy()
    assert flow.shape == (3, S, S, 2) and flow.dtype == np.float32
    np.testing.assert_allclose(flow, ref, atol=1e-4)
    single = LearnedFlow(path, runtime=runtime)(a[1], b[1])
    np.testing.assert_allclose(single, ref[1], atol=1e-4)


def test_learned_flow_other_sizes_pickling_and_errors(tiny_onnx, tmp_path):
    _, path = tiny_onnx
    flow = LearnedFlow(path)
    rng = np.random.default_rng(1)
    a, b = rng.integers(0, 256, (2, S, S, 3), dtype=np.uint8)
    small = flow(a, b)
    # The same frames at 128 x 128 (each pixel doubled) are resized back to these exactly, so
    # the flow is the 64 x 64 one resized and doubled: measured in the frame's own pixels.
    big = flow(a.repeat(2, 0).repeat(2, 1), b.repeat(2, 0).repeat(2, 1))
    assert big.shape == (2 * S, 2 * S, 2)
    expected = 2 * cv2.resize(small, (2 * S, 2 * S), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(big, expected, atol=1e-4)
    copy = pickle.loads(pickle.dumps(flow))
    np.testing.assert_array_equal(copy(a, b), small)
    with pytest.raises(ValueError, match="runtime"):
        LearnedFlow(path, runtime="tensorrt")
    with pytest.raises(FileNotFoundError):
        LearnedFlow(tmp_path / "missing.onnx")
    with pytest.raises(ValueError, match="one shape"):
        flow.batch(a[None], b[None, :16])


def test_clip_tracking_batches_the_learned_flow(tiny_onnx):
    _, path = tiny_onnx
    pairs = moving_square(1)
    frames = np.concatenate([pairs.frames[0], pairs.frames[0][::-1], pairs.frames[0]])

    class OnePairAtATime:
        def __init__(self, inner: LearnedFlow) -> None:
            self.inner = inner

        def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return self.inner(a, b)

    batched = AtomicActionExtractor(AtomicConfig(), flow=LearnedFlow(path))
    single = AtomicActionExtractor(AtomicConfig(), flow=OnePairAtATime(LearnedFlow(path)))
    a = extract_clip(frames, seed=0, extractor=batched)
    b = extract_clip(frames, seed=0, extractor=single)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], atol=1e-4)


def test_config_switch_names_the_estimator():
    assert AtomicConfig().flow == "dis"
    with pytest.raises(ValueError, match="AtomicConfig.flow"):
        AtomicConfig(flow="raft")
    assert isinstance(AtomicActionExtractor(AtomicConfig(flow="dis")).flow, DISFlow)
    assert isinstance(AtomicActionExtractor(AtomicConfig(flow="learned")).flow, LearnedFlow)
    ext = AtomicActionExtractor(AtomicConfig(flow="simulator"))
    frames = moving_square(1).frames[0]
    ext.reset(frames[0], seed=0)
    with pytest.raises(ValueError, match="simulator"):
        ext.step(frames[1])
    tokens = ext.step(frames[1], flow=np.zeros((S, S, 2), np.float32))
    assert tokens["atomic_flow"].shape == (16, 16, 16, 2)


def test_shipped_weights_are_small_and_run():
    assert WEIGHTS.is_file() and WEIGHTS.stat().st_size < 10e6
    assert (WEIGHTS.parent / "MODEL_CARD.md").is_file()
    pairs = moving_square(2)
    flow = LearnedFlow().batch(pairs.frames[:, 0], pairs.frames[:, 1])
    err = np.linalg.norm(flow - pairs.flow[:, 0], axis=-1)[pairs.foreground[:, 0]]
    zero = np.linalg.norm(pairs.flow[:, 0].astype(np.float32), axis=-1)[pairs.foreground[:, 0]]
    assert np.median(err) < np.median(zero)  # a trained net follows a moving textured square


@pytest.mark.parametrize(
    ("source", "flow", "estimator"),
    [("estimated", "dis", DISFlow), ("dis", "dis", DISFlow), ("learned", "learned", LearnedFlow),
     ("simulator", "simulator", type(None))],
)
def test_gym_make_switch(source, flow, estimator):
    env = gym.make("DRP/CheetahRun-v0", atomic_source=source)
    try:
        base = env.unwrapped
        assert base.atomic_config.flow == flow
        assert isinstance(base.extractor.flow, estimator)
        env.reset(seed=0)
        obs, *_ = env.step(env.action_space.sample())
        assert np.isfinite(obs["atomic_flow"]).all() and obs["atomic_mask"].sum() > 0
    finally:
        env.close()


def test_gym_make_refuses_an_unknown_source():
    with pytest.raises(ValueError, match="atomic_source"):
        gym.make("DRP/CheetahRun-v0", atomic_source="raft")


def test_drp_envs_runs_the_learned_flow_without_torch():
    code = (
        "import sys, numpy as np, gymnasium as gym, drp_envs\n"
        "from drp_envs.atomic import AtomicConfig, extract_clip\n"
        "env = gym.make('DRP/CheetahRun-v0', atomic_source='learned')\n"
        "env.reset(seed=0); obs, *_ = env.step(env.action_space.sample()); env.close()\n"
        "frames = np.zeros((3, 64, 64, 3), np.uint8)\n"
        "extract_clip(frames, config=AtomicConfig(flow='learned'))\n"
        "assert 'torch' not in sys.modules, 'drp_envs imported torch'\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")


def test_drp_extract_takes_the_switch():
    from drp_models.data.extract import add_command

    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers())
    args = parser.parse_args(["extract", "--data", "d", "--out", "o", "--flow", "learned"])
    assert args.flow == "learned"
    assert parser.parse_args(["extract", "--data", "d", "--out", "o"]).flow == AtomicConfig().flow
    with pytest.raises(SystemExit):
        parser.parse_args(["extract", "--data", "d", "--out", "o", "--flow", "simulator"])


def test_pair_validity_marks_what_gets_covered():
    # Body 1, a 10 x 10 square, moves 4 px right over body 0: the background it newly covers
    # cannot be followed into the next frame; the square and the rest can.
    camera = CameraView(np.zeros(3), np.eye(3), 45.0, S)
    bodies0 = np.zeros((S, S), np.int32)
    bodies1 = np.zeros((S, S), np.int32)
    bodies0[20:30, 20:30] = 1
    bodies1[20:30, 24:34] = 1
    geo0 = SceneGeometry(bodies0, bodies0, np.ones((S, S), np.float32), camera)
    geo1 = SceneGeometry(bodies1, bodies1, np.ones((S, S), np.float32), camera)
    fwd = np.zeros((S, S, 2), np.float32)
    fwd[20:30, 20:30] = (4, 0)
    bwd = np.zeros((S, S, 2), np.float32)
    bwd[20:30, 24:34] = (-4, 0)
    valid = pair_validity(fwd, bwd, geo0, geo1)
    assert valid[20:30, 20:30].all()  # the square
    assert not valid[20:30, 30:34].any()  # background covered by the square
    assert valid[:20].all() and valid[30:].all()
    fwd[5, 5] = (-10, 0)  # out of the frame
    assert not pair_validity(fwd, bwd, geo0, geo1)[5, 5]


def test_source_pairs_hold_exact_flow_both_ways():
    source = next(s for s in training_sources() if s.simulator == "dmc")
    [(_, pairs)] = list(source_pairs(source, episodes=1, pairs_per_episode=2, seed=0))
    assert pairs.frames.shape == (2, 2, S, S, 3) and pairs.flow.shape == (2, 2, S, S, 2)
    assert pairs.foreground[:, 0].any()
    # Forward then back returns to the start wherever the forward flow is observable.
    fwd, bwd = pairs.flow[0, 0].astype(np.float32), pairs.flow[0, 1].astype(np.float32)
    ys, xs = np.nonzero(pairs.valid[0, 0])
    tx = np.clip(np.rint(xs + fwd[ys, xs, 0]).astype(int), 0, S - 1)
    ty = np.clip(np.rint(ys + fwd[ys, xs, 1]).astype(int), 0, S - 1)
    assert np.abs(fwd[ys, xs] + bwd[ty, tx]).max() < 1.0
    assert pairs.valid[:, 0].mean() > 0.5
