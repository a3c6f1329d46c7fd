"""The demo's pieces on a tiny budget: fine-tune, score beside a random policy, and the content of
what it writes (the learning curve holds the run's evaluation points, the video the evaluation
episode's frames)."""

import json

import cv2
import gymnasium as gym
import matplotlib
import numpy as np
import pytest

from agents.apps.demo import add_command, curve_points, learning_curve_figure, run_demo
from drp_models.runtime.run_folder import METRICS_FILE

matplotlib.use("Agg")

TINY = dict(preset="tiny", seq_len=6, replay_capacity=2000, episode_steps=20,
            eval_episode_steps=10, prefill=20, eval_every=20, log_every=10, train_every=10,
            warmup_updates=1)
ENV = "DRP/WalkerRun-v0"  # its frames differ by reset seed (the video test tells them apart)
EVAL_SEED = 10_000  # run_demo's evaluation episodes start at 10_000 + seed
SCALE = 4  # evaluation videos are upscaled 4 x (agents.run.evaluation.write_video)


@pytest.fixture(scope="module")
def demo(small_pretrained, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, run_demo(out, steps=40, episodes=1, pretrained=str(small_pretrained),
                         env_id=ENV, **TINY)


def _eval_points(run):
    """(step, eval/return) of every line of metrics.jsonl that holds one, read directly."""
    lines = (run / METRICS_FILE).read_text().splitlines()
    entries = [json.loads(line) for line in lines if line.strip()]
    return [(e["step"], e["eval/return"]) for e in entries if "eval/return" in e]


def test_demo_result_matches_the_run(demo):
    out, result = demo
    assert result["env_steps"] == 40 and result["updates"] >= 2
    for key in ("agent_return", "random_return"):
        assert isinstance(result[key], float)
    saved = json.loads((out / "result.json").read_text())
    assert saved == result
    assert len(saved["agent_returns"]) == len(saved["random_returns"]) == 1
    assert saved["agent_return"] == pytest.approx(np.mean(saved["agent_returns"]))


def test_learning_curve_holds_the_runs_evaluation_points(demo):
    out, result = demo
    logged = _eval_points(out / "run")
    assert [s for s, _ in logged] == [20, 40]  # eval_every=20 over 40 env steps
    final = (result["env_steps"], result["agent_return"])
    expected = [p for p in logged if p[0] != final[0]] + [final]
    x, y = curve_points(out / "run", final)
    assert list(zip(x.tolist(), y.tolist(), strict=True)) == expected
    fig = learning_curve_figure(out / "run", result["random_return"], final, ENV)
    plotted = fig.axes[0].lines[0].get_xydata()
    np.testing.assert_array_equal(plotted, np.array(expected, float))
    assert fig.axes[0].lines[-1].get_ydata()[0] == result["random_return"]  # the random line

    png = cv2.imread(str(out / "curve.png"))
    assert png.shape == (456, 1200, 3)  # 10 x 3.8 inches at 120 dpi
    fig.canvas.draw()  # the PNG is this figure: same pixels
    drawn = np.asarray(fig.canvas.buffer_rgba())[..., 2::-1]
    np.testing.assert_array_equal(png, drawn)


def test_evaluation_video_has_the_episodes_frames(demo):
    out, result = demo
    steps = TINY["eval_episode_steps"]
    assert result["agent_lengths"] == [steps]  # walker-run does not end early
    capture = cv2.VideoCapture(str(out / "eval.mp4"))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame[..., ::-1])
    capture.release()
    assert len(frames) == steps + 1  # the reset frame, then one a step
    assert frames[0].shape == (64 * SCALE, 64 * SCALE, 3)
    env = gym.make(ENV, max_episode_steps=steps)
    try:
        first = env.reset(seed=EVAL_SEED)[0]["pixels"]
        other = env.reset(seed=EVAL_SEED + 1)[0]["pixels"]
    finally:
        env.close()
    small = cv2.resize(frames[0], (64, 64), interpolation=cv2.INTER_AREA).astype(int)
    error = np.abs(small - first.astype(int)).mean()
    assert error < 6 and error < np.abs(small - other.astype(int)).mean() / 3
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.5  # it moves


def test_demo_resumes_its_run_and_sets_aside_one_made_with_other_settings(small_pretrained,
                                                                       tmp_path, capsys):
    """Run again with the same settings, the demo resumes its finished run (no new update);
    with other settings (say, a newer version's defaults) it moves the old run aside and
    starts afresh instead of refusing."""
    kwargs = dict(steps=25, episodes=1, pretrained=str(small_pretrained), env_id=ENV, **TINY)
    first = run_demo(tmp_path, **kwargs)
    again = run_demo(tmp_path, **kwargs)
    assert again["updates"] == first["updates"] and not (tmp_path / "run.previous").exists()
    fresh = run_demo(tmp_path, **{**kwargs, "horizon": 2})
    assert (tmp_path / "run.previous" / "config.json").exists()
    assert "moved it to" in capsys.readouterr().err
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["finetune"]["horizon"] == 2 and fresh["env_steps"] == 25


def test_demo_command_defaults():
    import argparse

    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers())
    args = parser.parse_args(["demo"])
    assert args.out == "runs/demo" and args.steps > 1000
