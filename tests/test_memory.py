"""The update-memory estimate scales with the batch and refuses runs that cannot fit."""

import pytest

from agents.run.finetuner import Finetuner
from agents.run.memory import UpdateMemoryError, estimate_update_memory


def _estimate(ft):
    return estimate_update_memory(ft.world_model, ft.behavior, ft.observation_space)


def _ft(**overrides):
    return Finetuner.from_env("DRP/Reach-v0", variant="scratch", preset="tiny", seed=0,
                              **overrides)


def test_estimate_grows_with_batch_and_sequence():
    small, large = _ft(batch_size=2, memory_check=False), _ft(batch_size=6, memory_check=False)
    try:
        a, b = _estimate(small), _estimate(large)
        assert a.params == b.params > 0
        assert b.activations == pytest.approx(3 * a.activations, rel=0.01)
        longer = _ft(batch_size=2, seq_len=16, memory_check=False)
        try:
            c = _estimate(longer)
            assert c.activations > 2 * a.activations  # 16 steps against 4
        finally:
            longer.close()
    finally:
        small.close()
        large.close()


def test_a_run_that_cannot_fit_is_refused_naming_the_setting():
    with pytest.raises(UpdateMemoryError, match=r"needs about .* GiB .* set batch_size=\d+"):
        _ft(batch_size=2_000_000)
    ft = _ft(batch_size=2_000_000, memory_check=False)  # the check can be skipped
    ft.close()
