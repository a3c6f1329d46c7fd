"""The demo's pieces on a tiny budget: fine-tune, score beside a random policy, curve and video."""

import json

from agents.demo import add_command, run_demo

TINY = dict(preset="tiny", seq_len=6, replay_capacity=2000, episode_steps=20,
            eval_episode_steps=10, prefill=20, eval_every=20, log_every=10, train_every=10,
            warmup_updates=1)


def test_demo_writes_score_curve_and_video(small_pretrained, tmp_path):
    result = run_demo(tmp_path, steps=40, episodes=1, pretrained=str(small_pretrained), **TINY)
    assert result["env_steps"] == 40 and result["updates"] >= 2
    for key in ("agent_return", "random_return"):
        assert isinstance(result[key], float)
    assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "eval.mp4").stat().st_size > 1000
    saved = json.loads((tmp_path / "result.json").read_text())
    assert saved["agent_returns"] == result["agent_returns"]
    assert len(saved["random_returns"]) == 1


def test_demo_command_defaults():
    import argparse

    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers())
    args = parser.parse_args(["demo"])
    assert args.out == "runs/demo" and args.steps > 1000
