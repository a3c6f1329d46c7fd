"""IntrinsicBonus: shape, sign, queue filling, determinism, novelty ordering, state round trip."""

import pytest
import torch

from agents.model.intrinsic import IntrinsicBonus


def features(seed: int, batch: int = 4, steps: int = 10, dim: int = 32, shift: float = 0.0):
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(batch, steps, dim, generator=generator) + shift


def test_novel_features_get_a_larger_bonus_than_familiar_ones():
    """The bonus is the mean distance to the k nearest queue entries of the window-averaged,
    projected feature: a sequence far from everything seen gets more than one seen before."""
    bonus = IntrinsicBonus(feature_dim=32, k=4, queue_size=512, avg_window=1)
    familiar = torch.zeros(2, 10, 32)
    for _ in range(5):  # the queue fills with (near) the same point
        bonus(familiar + 0.01 * torch.randn(2, 10, 32, generator=torch.Generator().manual_seed(1)))
    far = torch.full((1, 10, 32), 50.0)
    mixed = torch.cat([familiar[:1], far], 0)
    out = bonus(mixed)
    assert out.shape == (2, 10) and not out.requires_grad
    assert float(out[1].min()) > 10 * float(out[0].max())
    # the raw value before normalisation: mean distance to the 4 nearest projected entries
    raw = IntrinsicBonus(feature_dim=32, k=1, queue_size=8, avg_window=1, norm_momentum=1.0)
    x = torch.randn(1, 2, 32)
    out = raw(x)  # each point's nearest entry is itself: distance 0
    torch.testing.assert_close(out, torch.zeros(1, 2))


def test_queue_fills_up_to_its_size():
    bonus = IntrinsicBonus(feature_dim=32, queue_size=100)
    bonus(features(0))  # 40 points
    assert bonus.queue_count == 40
    bonus(features(1))
    bonus(features(2))
    assert bonus.queue_count == 100  # capped
    assert bonus.queue.abs().sum(dim=1).gt(0).all()


def test_deterministic_under_seed():
    a, b = IntrinsicBonus(32, queue_size=256, seed=7), IntrinsicBonus(32, queue_size=256, seed=7)
    for step in range(3):
        torch.testing.assert_close(a(features(step)), b(features(step)))
    c = IntrinsicBonus(32, queue_size=256, seed=8)
    assert not torch.equal(c.projection, a.projection)


def test_larger_for_novel_features():
    bonus = IntrinsicBonus(feature_dim=32, k=8, queue_size=512, avg_window=1)
    for step in range(10):  # familiar region around the origin
        bonus(features(step, batch=8))
    familiar = features(100, batch=2)
    novel = features(101, batch=2, shift=6.0)
    out = bonus(torch.cat([familiar, novel]))
    assert out[2:].min() > out[:2].max()


def test_window_average_smooths_features():
    # With a window of 5, a single-step spike is diluted; with a window of 1 it is not.
    spike = torch.zeros(1, 10, 8)
    spike[0, 9] = 10.0
    ref = torch.zeros(6, 10, 8)
    raw, smooth = IntrinsicBonus(8, avg_window=1, k=4), IntrinsicBonus(8, avg_window=5, k=4)
    for model in (raw, smooth):
        model(ref)
    assert raw(spike)[0, 5] < 1e-6  # steps 5..9 average includes the spike only with window 5
    assert smooth(spike)[0, 5] > 0


def test_state_dict_round_trip_and_bad_input():
    bonus = IntrinsicBonus(32, queue_size=64, seed=1)
    bonus(features(0))
    copy = IntrinsicBonus(32, queue_size=64, seed=99)
    copy.load_state_dict(bonus.state_dict())
    torch.testing.assert_close(copy(features(5)), bonus(features(5)))
    with pytest.raises(ValueError, match="features must have shape"):
        bonus(torch.zeros(4, 32))
    with pytest.raises(ValueError, match="queue"):
        IntrinsicBonus(32, queue_size=16).load_state_dict(bonus.state_dict())
