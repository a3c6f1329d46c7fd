"""Fine-tuning paths that learning depends on: one a^agg for acting and training, the prefill
hand-off, which parameters L_action trains (z_grad), and return normalisation."""


import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.model.aggregation import BlockWindows, episode_blocks, sequence_blocks
from agents.model.behavior import ActorCritic, ReturnNormalizer
from agents.model.config import FinetuneConfig
from agents.model.variants import get_variant
from agents.model.world_model import WorldModel
from agents.run.replay import ReplayBuffer
from drp_envs.atomic import TokenSpec
from drp_models.config import get_preset
from drp_models.model import DRPModel
from drp_models.pretrained import load_pretrained
from drp_models.runtime.device import autocast

KEYS = ("atomic_flow", "atomic_coords", "atomic_mask")


def token_stream(lengths, k=16, p=16, seed=0):
    """Atomic tokens of consecutive episodes: dict of [1, L, ...] tensors + is_first/step."""
    rng = np.random.default_rng(seed)
    total = sum(lengths)
    mask = rng.uniform(size=(1, total, k)) > 0.2  # bool, as the model reads it
    first = np.zeros((1, total), bool)
    step = np.zeros((1, total), np.int64)
    at = 0
    for n in lengths:
        first[0, at] = True
        mask[0, at] = False  # a reset step has no previous frame
        step[0, at:at + n] = np.arange(n)
        at += n
    out = {"atomic_flow": rng.normal(size=(1, total, k, p, p, 2)).astype(np.float32),
           "atomic_coords": rng.uniform(size=(1, total, k, 2)).astype(np.float32),
           "atomic_mask": mask, "is_first": first, "episode_step": step}
    return {key: torch.as_tensor(v) for key, v in out.items()}


@pytest.fixture(scope="module")
def drp_wm():
    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", agg_window=4)
    return WorldModel(cfg, get_variant("drp"), 4, DRPModel(get_preset("small")), seed=0)


def test_block_structure_of_episodes():
    first = torch.tensor([[False, False, True, False, False, False, False, True, False]])
    step = torch.tensor([[5, 6, 0, 1, 2, 3, 4, 0, 1]])
    pos, seg = episode_blocks(step, first, 4)
    assert pos.tolist() == [[1, 2, 0, 1, 2, 3, 0, 0, 1]]
    assert seg.tolist() == [[0, 0, 1, 1, 1, 1, 2, 3, 3]]  # new block at 0 and at every start
    pos, seg = sequence_blocks(step, first, 4)  # the sequence's own start also starts a clip
    assert pos.tolist() == [[0, 1, 0, 1, 2, 3, 0, 0, 1]]
    assert seg.tolist() == [[1, 1, 2, 2, 2, 2, 3, 4, 4]]


@torch.no_grad()
def test_acting_and_training_give_the_same_a_agg(drp_wm):
    """Over two episodes, and for training windows that cross the boundary or start mid-block,
    the a^agg the agent acts on equals the one the training path computes (atol 1e-5)."""
    wm = drp_wm
    stream = token_stream([9, 11])
    windows = BlockWindows(1, wm.config.agg_window)
    acted = torch.cat([wm.online_aggregate(windows, {k: stream[k][:, t] for k in KEYS},
                                           stream["is_first"][:, t]) for t in range(20)])
    context, length = wm.context, 6
    assert context == wm.config.agg_window - 1
    for start in (5, 7, 12, 14):  # 5 and 7 cross the episode boundary at step 9
        batch = {k: v[:, start - context:start + length] for k, v in stream.items()}
        trained = wm.aggregate(batch, context)[0]
        torch.testing.assert_close(trained, acted[start:start + length], atol=1e-5, rtol=0)
    # the previous episode's tokens never reach a^agg after the boundary
    changed = {k: v.clone() for k, v in stream.items()}
    changed["atomic_flow"][:, :9] += 3.0
    batch = {k: v[:, 5 - context:5 + length] for k, v in changed.items()}
    torch.testing.assert_close(wm.aggregate(batch, context)[0, 4:], acted[9:11], atol=1e-5,
                               rtol=0)


@pytest.fixture(scope="module")
def acted_on_walker():
    """The shipped DRP model under a world model; 40 steps of DRP/WalkerRun-v0 (9-step
    episodes, random actions) written to a real replay, and the a^agg the acting side computed
    from the env's own float observations at each step, in the order of the replay writes (the
    reward field carries that index, so a sampled window says which steps it holds)."""
    torch.manual_seed(0)
    model = load_pretrained("drp-small-sim", device="cpu")
    cfg = FinetuneConfig.for_env("DRP/WalkerRun-v0", "tiny", agg_window=4)
    env = gym.make("DRP/WalkerRun-v0", max_episode_steps=9,
                   **TokenSpec.from_model(model.config).env_kwargs())
    a = env.action_space.shape[0]
    wm = WorldModel(cfg, get_variant("drp"), a, model, seed=0)
    replay = ReplayBuffer(1000, env.observation_space, a, seq_len=6, seed=0, context=wm.context)
    windows, acted = BlockWindows(1, cfg.agg_window), []

    def store(obs, action, first, terminal):
        replay.add(obs, action, float(len(acted)), first, terminal)
        with torch.no_grad():  # as filter_step: the observation as a batch of one env
            step = wm.to_torch({k: v[None] for k, v in obs.items()})
            acted.append(wm.online_aggregate(windows, step, torch.tensor([first]))[0])

    rng, episode = np.random.default_rng(0), 0
    obs, _ = env.reset(seed=episode)
    store(obs, np.zeros(a, np.float32), True, False)
    while len(acted) < 40:
        action = rng.uniform(-1, 1, a).astype(np.float32)
        obs, _, terminated, truncated, _ = env.step(action)
        store(obs, action, False, bool(terminated))
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=episode)
            store(obs, np.zeros(a, np.float32), True, False)
    env.close()
    return wm, replay, torch.stack(acted)


# The replay keeps flow as int8 codes of each patch (error <= max|u_k| / 254 a value) and the
# coordinates as float16 (2^-11 relative); bf16 rounds the inputs of each product to 2^-9.
# 2 % of |a^agg| is five quantisation steps of the flow; a step off in time or a block cut in
# the wrong place moves a^agg by far more (asserted below).
AGG_STORAGE_RTOL = 0.02


@pytest.mark.parametrize("precision", ["configured", "bf16"])
def test_a_agg_from_the_replay_matches_acting(acted_on_walker, precision):
    """a^agg of the training path, on windows sampled from the real replay (int8 flow, float16
    coordinates, bool mask) under the training autocast (``configured``: what
    ``WorldModel.losses`` uses here; ``bf16``: what it uses on CUDA and bf16 CPUs), is the a^agg
    the acting side computed from the env's float observations, within the storage precision."""
    wm, replay, acted = acted_on_walker
    cfg = wm.config
    gap = (acted[1:] - acted[:-1]).norm(dim=-1) / acted[1:].norm(dim=-1)
    assert float(gap.median()) > 10 * AGG_STORAGE_RTOL  # the tolerance can tell steps apart
    batch = replay.sample(48)
    first = batch["is_first"][:, replay.context:]
    assert first[:, 1:].any() and (batch["episode_step"][:, replay.context] % 4 != 0).any()
    if precision == "bf16":
        region = torch.autocast("cpu", dtype=torch.bfloat16)
    else:
        speed = cfg.performance
        region = autocast(wm.device, cpu=speed.cpu_bf16_world_model, enabled=speed.amp)
    with torch.no_grad(), region:
        trained = wm.aggregate(wm.to_torch(batch), replay.context).float()
    want = acted[torch.as_tensor(batch["reward"][:, replay.context:]).long()]
    error = (trained - want).norm(dim=-1) / want.norm(dim=-1)
    assert float(error.max()) < AGG_STORAGE_RTOL, float(error.max())


def test_replay_counts_episode_steps_and_returns_context():
    from gymnasium import spaces

    space = spaces.Dict({"pixels": spaces.Box(0, 255, (8, 8, 3), np.uint8)})
    buf = ReplayBuffer(200, space, action_dim=2, seq_len=5, seed=0, context=3)
    for t in range(30):
        first = t in (0, 11)
        buf.add({"pixels": np.full((8, 8, 3), t, np.uint8)}, np.zeros(2), 0.0, first, False)
    assert buf.num_sequences() == 30 - 8 + 1
    batch = buf.sample(16)
    assert batch["pixels"].shape[:2] == (16, 8)
    t0 = batch["pixels"][:, :, 0, 0, 0].astype(int)  # the step index written above
    assert (np.diff(t0, axis=1) == 1).all()  # consecutive steps
    expected = np.where(t0 >= 11, t0 - 11, t0)
    np.testing.assert_array_equal(batch["episode_step"], expected)


def test_prefill_hands_over_to_the_actor_at_an_episode_start(small_pretrained):
    """During the prefill no action comes from the actor; after it each env acts at random
    until its next episode starts and with the actor from that episode's first step on. The
    filter is fed what the env did: is_first exactly at the env's reset observations, with a
    zero previous action there and the action the env took everywhere else.

    Here the prefill (10 env steps) ends in the middle of the second 7-step episode."""
    from agents.run.finetuner import Finetuner

    prefill, length = 10, 7
    ft = Finetuner.from_env("DRP/Reach-v0", pretrained=str(small_pretrained), preset="tiny",
                            seed=0, prefill=prefill, episode_steps=length, warmup_updates=0,
                            train_every=1000, eval_every=10_000, checkpoint_every=10_000,
                            intrinsic_weight=0.0, seq_len=4, agg_window=4)
    stored, acts = [], []  # every replay write in order; every call of the actor
    add, act = ft.replay.add, ft.act

    def record_add(obs, action, reward, is_first, is_terminal, env_index=0):
        stored.append((obs["pixels"].copy(), np.asarray(action, np.float32).copy(),
                       bool(is_first)))
        add(obs, action, reward, is_first, is_terminal, env_index=env_index)

    def record_act(state, obs, sample=False):
        seen = (len(stored), obs["pixels"][0].copy(), bool(state.is_first[0]),
                state.prev_action[0].numpy().copy())
        action = act(state, obs, sample=sample)
        acts.append((*seen, action[0].copy()))
        return action

    ft.replay.add, ft.act = record_add, record_act
    try:
        ft.train(25, progress=False)
    finally:
        ft.close()
    # stored[0] is the first reset; stored[j] the result of vector step j (its action a_{j-1}
    # is stored there, zeros where the step was an autoreset, which takes no action)
    firsts = [j for j, (_, _, first) in enumerate(stored) if first]
    assert firsts == list(range(0, len(stored), length + 1))  # every `length` steps + reset
    # the actor is asked at every vector step made once `prefill` env steps were taken
    env_steps = np.cumsum([0] + [not first for _, _, first in stored[1:]])
    acting = [j for j in range(1, len(stored)) if env_steps[j - 1] >= prefill]
    assert [j for j, *_ in acts] == acting
    handover = next(j for j in acting if stored[j - 1][2])  # the first episode start after
    assert handover == 2 * (length + 1) + 1 > acting[0]  # ... the prefill, not its end
    for j, pixels, is_first, prev_action, action in acts:
        decided_on, taken, _ = stored[j - 1], stored[j][1], stored[j][2]
        np.testing.assert_array_equal(pixels, decided_on[0])  # the latest observation
        assert is_first == decided_on[2]  # a real episode start, and only there
        np.testing.assert_array_equal(prev_action, 0.0 if is_first else decided_on[1])
        if stored[j][2]:  # an autoreset step: its action is ignored
            continue
        if j >= handover:
            np.testing.assert_array_equal(taken, action)
        else:  # still random: the actor's action is not the one taken
            assert not np.allclose(taken, action)


def _grads(module):
    return [p.grad for p in module.parameters()]


@pytest.mark.parametrize("z_grad", ["detached", "stack"])
def test_z_grad_decides_whether_l_action_trains_the_pretrained_stack(z_grad):
    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/WalkerRun-v0", "tiny", z_grad=z_grad, agg_window=4)
    assert cfg.use_image_embed  # DMCR: the image embedding path is exercised too
    wm = WorldModel(cfg, get_variant("drp"), 6, DRPModel(get_preset("small")), seed=0)
    from test_world_model import make_batch

    batch = make_batch(a=6, t=5, seed=3)
    losses, _, _ = wm.losses(batch)
    assert set(losses) == {"mae", "dyn", "action"}
    wm.zero_grad(set_to_none=True)
    losses["action"].backward(retain_graph=True)
    dyn, dae = wm.pretrained.dynamics, wm.pretrained.mae.encoder
    reached = {name: any(g is not None and g.abs().sum() > 0 for g in _grads(m))
               for name, m in (("rssm", dyn.rssm), ("encoder", dyn.encoder), ("dae", dae),
                               ("decoder", dyn.decoder), ("asdm", wm.rssm))}
    assert reached["asdm"]
    assert not reached["decoder"]  # no image term of L_action reads the pre-trained decoder
    want = z_grad == "stack"
    assert reached["rssm"] == want and reached["encoder"] == want and reached["dae"] == want
    # L_dyn always trains the latent dynamics model and, through a^agg, the DAE; L_MAE the DAE
    wm.zero_grad(set_to_none=True)
    losses["dyn"].backward(retain_graph=True)
    assert all(g is not None for g in _grads(dyn.rssm)) and all(g is None for g in
                                                                 _grads(wm.rssm))
    assert any(g is not None and g.abs().sum() > 0 for g in _grads(dae))
    wm.zero_grad(set_to_none=True)
    losses["mae"].backward()
    assert all(g is None for g in _grads(dyn)) and any(g is not None for g in _grads(dae))


def test_return_normalisation_keeps_the_actor_loss_scale():
    """Returns of 1e2-1e3 give a normalised actor term of order 1; returns within a range
    below 1 are not amplified."""
    norm = ReturnNormalizer(decay=0.99)
    gen = torch.Generator().manual_seed(0)
    for _ in range(600):
        returns = 100.0 + 900.0 * torch.rand(16, 512, generator=gen)
        scale = norm.update(returns)
    assert 700 < float(scale) < 900  # ~ the 5-95 percentile range, 810
    assert float((returns / scale).abs().mean()) < 1.0
    small = ReturnNormalizer()
    for _ in range(600):
        scale = small.update(0.2 * torch.rand(16, 512, generator=gen))
    assert float(scale) == 1.0


def test_actor_loss_is_divided_by_the_return_scale():
    """With return_norm the actor's returns are divided by the scale: on returns of ~1e3 the
    actor loss shrinks by that factor (the entropy term, weight 1e-4, keeps its size)."""
    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", agg_window=4)
    wm = WorldModel(cfg, get_variant("scratch"), 4, seed=0)
    with torch.no_grad():  # a reward head that predicts ~100 a step, varying with the state
        wm.reward.net[-1].bias.fill_(100.0)
        wm.reward.net[-1].weight.normal_(0.0, 20.0)
    start = wm.rssm.initial(64)
    losses = {}
    for flag in (False, True):
        torch.manual_seed(1)
        ac = ActorCritic(wm.rssm.feature_dim, 4, FinetuneConfig.for_env(
            "DRP/Reach-v0", "tiny", return_norm=flag))
        for _ in range(200 if flag else 1):  # warm the EMA up on the same returns
            torch.manual_seed(1)
            actor_loss, _, metrics = ac.losses(wm, start)
        losses[flag] = (float(actor_loss.detach()), metrics["behavior/return_scale"])
    (raw, one), (normed, scale) = losses[False], losses[True]
    assert one == 1.0 and scale > 10.0
    assert abs(raw) > 500
    assert normed == pytest.approx(raw / scale, rel=0.05)
