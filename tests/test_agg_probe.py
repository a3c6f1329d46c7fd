"""The a^agg probe's statistics (benchmarks/agg_probe.py): the pairing of features with actions
and the held-out R^2 it reports."""

import numpy as np
import pytest
import torch

from benchmarks.agg_probe import agg_features, lagged, ridge_r2
from drp_envs.atomic import ATOMIC_KEYS
from drp_models import DRPModel
from drp_models.config import get_preset


def test_ridge_r2_is_one_for_a_linear_map_and_zero_for_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 5))
    w = rng.normal(size=(5, 2))
    y = x @ w + 0.5
    assert ridge_r2(x[:1500], y[:1500], x[1500:], y[1500:], alpha=1e-6) == pytest.approx(1.0,
                                                                                     abs=1e-6)
    noise = rng.normal(size=(2000, 2))
    assert abs(ridge_r2(x[:1500], noise[:1500], x[1500:], noise[1500:], alpha=1.0)) < 0.03


def test_lagged_pairs_action_t_with_step_t_plus_1_plus_lag():
    ep = {"actions": np.arange(6, dtype=float)[:, None]}
    feats = {id(ep): np.arange(6, dtype=float)[:, None] * 10}
    x0, y0 = lagged([ep], feats, 0, stack=False)
    assert np.array_equal(x0[:, 0], y0[:, 0] * 10)
    x1, y1 = lagged([ep], feats, 1, stack=False)
    assert np.array_equal(x1[:, 0], (y1[:, 0] + 1) * 10) and len(y1) == 5
    xs, ys = lagged([ep], feats, 1, stack=True)
    assert xs.shape == (5, 2) and np.array_equal(xs[:, 0], ys[:, 0] * 10)


def test_agg_features_follow_the_block_rule():
    """Step 24 (position 0 of the second block: the reset frame is position 0 of the first)
    reads no earlier frame: changing the first block's tokens leaves it unchanged."""
    torch.manual_seed(0)
    cfg = get_preset("small")
    model = DRPModel(cfg).eval()
    k, p = cfg.dae.num_points, cfg.dae.patch_size
    rng = np.random.default_rng(0)
    n = 30
    tokens = {"atomic_flow": rng.normal(size=(n, k, p, p, 2)).astype(np.float32),
              "atomic_coords": rng.uniform(size=(n, k, 2)).astype(np.float32),
              "atomic_mask": np.ones((n, k), np.float32)}
    assert set(tokens) == set(ATOMIC_KEYS)
    a = agg_features(model, {"tokens": tokens})
    changed = {**tokens, "atomic_flow": tokens["atomic_flow"].copy()}
    changed["atomic_flow"][:24] += 1.0
    b = agg_features(model, {"tokens": changed})
    assert a.shape == (n, cfg.dae.dim)
    assert not np.allclose(a[23], b[23])
    np.testing.assert_allclose(a[24:], b[24:], atol=1e-5)
