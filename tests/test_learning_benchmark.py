"""The learning benchmark's bookkeeping (benchmarks/learning.py): which runs count as finished and
the ablation table written from the runs' numbers."""

import argparse

import torch

from benchmarks.learning import ablation_table, finished, run_dir, summarize
from benchmarks.paper_reference import PAPER, paper_cell
from drp_models.runtime.checkpoint import checkpoint_path, save_checkpoint


def _run(variant, seed, ret, success):
    return {"variant": variant, "seed": seed, "returns": [ret, ret], "success_rate": success,
            "wall_s": 60.0, "env_steps": 4000, "updates": 700}


def _numbers():
    runs = [_run("drp", 0, 600.0, 0.2), _run("drp", 1, 800.0, 0.4),
            _run("no-pre", 0, 500.0, 0.1), _run("mlp-adapter", 1, 900.0, 0.0),
            _run("no-dyn", 0, 400.0, 0.0), _run("no-dyn", 1, 900.0, 0.0)]
    randoms = {0: {"returns": [200.0], "success_rate": 0.0},
               1: {"returns": [220.0], "success_rate": 0.0}}
    return summarize("DRP/Reach-v0", runs, randoms)[1]


def test_ablation_table_rows_hold_the_runs_differences_to_drp_and_the_paper():
    table = ablation_table("DRP/Reach-v0", _numbers(), missing=["no-intra"])
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in table.splitlines()[2:]}
    assert list(rows) == ["drp", "no-pre", "mlp-adapter", "no-dyn", "no-intra"]
    assert rows["drp"][2:5] == ["2", "700.0 +- 100.0", "-"]
    # the difference is paired on the seeds both have: seed 0 for no-pre, seed 1 for mlp-adapter
    assert rows["no-pre"][3:6] == ["500.0 +- 0.0", "-100.0 (1)", "0.10"]
    assert rows["mlp-adapter"][4] == "+100.0 (1)"
    assert rows["no-dyn"][4] == "-50.0 (2)"
    assert rows["no-intra"][3] == "not run"
    assert rows["drp"][1] == PAPER["drp"].label
    assert rows["drp"][-1].rstrip(" |") == "WalkerRun 681 +- 39; HopperStand 796 +- 114"
    assert rows["mlp-adapter"][-1].rstrip(" |") == PAPER["mlp-adapter"].finding
    assert "random policy" not in rows


def test_paper_cell_names_every_variant():
    from agents.model.variants import VARIANTS

    assert set(PAPER) == set(VARIANTS)
    assert paper_cell("no-dyn") == "WalkerRun 613; HopperStand 708"
    assert all(paper_cell(v) for v in VARIANTS)


def test_a_run_is_finished_once_it_holds_the_budgets_checkpoint(tmp_path):
    args = argparse.Namespace(logdir=str(tmp_path), steps=4000)
    folder = run_dir(args, "DRP/Reach-v0", "drp", 0)
    assert not finished(args, "DRP/Reach-v0", "drp", 0)
    save_checkpoint(checkpoint_path(folder, 3000), {"x": torch.zeros(1)})
    assert not finished(args, "DRP/Reach-v0", "drp", 0)
    save_checkpoint(checkpoint_path(folder, 4000), {"x": torch.zeros(1)})
    assert finished(args, "DRP/Reach-v0", "drp", 0)


def test_a_finished_runs_stored_evaluation_is_read_back_not_rerun(tmp_path, monkeypatch):
    import json

    import benchmarks.learning as learning

    args = argparse.Namespace(logdir=str(tmp_path), steps=4000, eval_episodes=10,
                              episode_steps=150)
    folder = run_dir(args, "DRP/Reach-v0", "drp", 0)
    save_checkpoint(checkpoint_path(folder, 4000), {"x": torch.zeros(1)})
    stored = {"variant": "drp", "seed": 0, "score": 0.3, "returns": [1.0, 3.0]}
    (folder / learning.EVAL_FILE).write_text(json.dumps(
        {"key": learning._eval_key(args), "result": stored}))

    def no_subprocess(*a, **k):
        raise AssertionError("a stored evaluation must not start a run")

    monkeypatch.setattr(learning.subprocess, "run", no_subprocess)
    assert learning.run_one(args, "DRP/Reach-v0", "drp", 0) == stored
    # other evaluation settings: the stored result does not count
    args.eval_episodes = 5
    assert learning.cached_result(args, "DRP/Reach-v0", "drp", 0) is None


def test_ablation_plot_has_a_bar_per_variant_and_a_dot_per_seed(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from benchmarks.learning import plot_ablation

    captured = {}
    original = plt.Figure.savefig

    def keep(fig, *a, **k):
        captured["fig"] = fig
        return original(fig, *a, **k)

    plt.Figure.savefig = keep
    try:
        out = plot_ablation("DRP/Reach-v0", _numbers(), tmp_path / "bars.png")
    finally:
        plt.Figure.savefig = original
    ax = captured["fig"].axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == [
        "drp (2)", "no-pre (1)", "mlp-adapter (1)", "no-dyn (2)"]
    assert [round(b.get_width(), 1) for b in ax.patches] == [700.0, 500.0, 900.0, 650.0]
    dots = sorted(x for line in ax.lines if line.get_marker() == "o" for x in line.get_xdata())
    assert dots == [400.0, 500.0, 600.0, 800.0, 900.0, 900.0]
    assert Image.open(out).size == (840, round((0.45 * 4 + 1.4) * 120))


def test_a_started_run_resumes_with_its_own_weights(tmp_path):
    from benchmarks.learning import finetune_command

    args = argparse.Namespace(logdir=str(tmp_path), steps=4000, eval_episodes=10,
                              episode_steps=150, preset="small", prefill=1000, eval_every=1000,
                              pretrained={"drp": "some/folder"}, set=None)
    cmd = finetune_command(args, "DRP/Reach-v0", "drp", 0)
    assert cmd[cmd.index("--pretrained") + 1] == "some/folder"
    save_checkpoint(checkpoint_path(run_dir(args, "DRP/Reach-v0", "drp", 0), 1000),
                    {"x": torch.zeros(1)})
    assert "--pretrained" not in finetune_command(args, "DRP/Reach-v0", "drp", 0)


def _write_curve(args, task, variant, seed, points):
    import json

    folder = run_dir(args, task, variant, seed)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "metrics.jsonl", "w") as f:
        for step, value in points:
            f.write(json.dumps({"step": step, "eval/success_rate": value}) + "\n")


def test_curve_area_is_the_mean_score_over_the_env_steps(tmp_path):
    from benchmarks.learning import curve_area

    args = argparse.Namespace(logdir=str(tmp_path))
    _write_curve(args, "DRP/Reach-v0", "drp", 0, [(0, 0.0), (1000, 1.0), (3000, 1.0)])
    # trapezoids: 0.5 * 1000 + 1.0 * 2000 over 3000 steps
    assert abs(curve_area(args, "DRP/Reach-v0", "drp", 0, "eval/success_rate")
               - 2500 / 3000) < 1e-12
    _write_curve(args, "DRP/Reach-v0", "drp", 1, [(0, 0.5)])
    assert curve_area(args, "DRP/Reach-v0", "drp", 1, "eval/success_rate") is None


def test_interval_table_gives_each_variant_an_iqm_inside_its_bootstrap_interval(tmp_path):
    import numpy as np

    from benchmarks.learning import interval_table

    args = argparse.Namespace(logdir=str(tmp_path))
    successes = {"drp": [0.0, 0.2, 0.4, 0.6, 1.0], "scratch": [0.5, 0.5, 0.5, 0.5, 0.5]}
    runs = []
    for variant, values in successes.items():
        for seed, value in enumerate(values):
            runs.append(_run(variant, seed, 100.0, value))
            _write_curve(args, "DRP/Reach-v0", variant, seed, [(0, 0.0), (100, value)])
    randoms = {s: {"returns": [1.0], "success_rate": 0.0} for s in range(5)}
    table, numbers = interval_table(args, "DRP/Reach-v0", runs, randoms, reps=2000)
    drp = numbers["drp"]
    # IQM of five values: the mean of the middle three (with rliable's 25% trimming: 0.2..0.6)
    assert abs(drp["iqm"] - 0.4) < 1e-9
    assert drp["ci95"][0] <= drp["iqm"] <= drp["ci95"][1] and drp["ci95"][0] < drp["ci95"][1]
    assert numbers["scratch"]["ci95"] == [0.5, 0.5]  # no spread, no interval
    assert drp["per_seed"] == successes["drp"]
    assert np.isclose(drp["area_iqm"], 0.2)  # half of each seed's final value, IQM 0.4 / 2
    assert numbers["random policy"]["iqm"] == 0.0
    assert "| drp | 5 | 0.40 [" in table
