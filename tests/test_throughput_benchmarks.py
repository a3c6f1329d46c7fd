"""The pre-training benchmark's schedule row (benchmarks/pretrain_throughput.py): a `drp pretrain`
run's mean step, mixed from the two stages' figures, round by round when timed side by side."""

import pytest

from benchmarks.pretrain_throughput import schedule_row


def _side_by_side(old, new):
    return {"baseline_rounds_s": old, "new_rounds_s": new}


def test_schedule_row_mixes_each_rounds_stage_figures_and_takes_the_median_ratio():
    results = {
        "small batch 16 deconstruct": _side_by_side([0.3, 0.3, 0.6], [0.1, 0.2, 0.2]),
        "small batch 16 recompose": _side_by_side([0.9, 1.2, 0.9], [0.3, 0.3, 0.6]),
    }
    row = schedule_row(results, "small batch 16", 0.25)
    # rounds: old 0.75 / 0.975 / 0.825, new 0.25 / 0.275 / 0.5
    assert row["speedups"] == pytest.approx([3.0, 0.975 / 0.275, 1.65])
    assert row["median_speedup"] == pytest.approx(3.0)
    assert row["baseline_s"] == pytest.approx(0.825) and row["new_s"] == pytest.approx(0.275)
    assert row["deconstruct_fraction"] == 0.25


def test_schedule_row_of_one_tree_and_its_refusals():
    results = {"small batch 8 deconstruct": {"s_per_update": 0.1},
               "small batch 8 recompose": {"s_per_update": 0.3}}
    row = schedule_row(results, "small batch 8", None)  # the field's default: half and half
    assert row == {"s_per_update": pytest.approx(0.2), "deconstruct_fraction": 0.5}
    assert schedule_row(results, "small batch 16", 0.5) is None  # that case was not timed
    results["small batch 8 recompose"] = {"oom": "out of memory"}
    assert schedule_row(results, "small batch 8", 0.5) is None
    results["small batch 8 recompose"] = {"s_per_update": 0.3}
    with pytest.raises(SystemExit, match="deconstruct-fraction"):
        schedule_row(results, "small batch 8", 1.5)
