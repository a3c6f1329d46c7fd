"""Finetuner end to end on a real DRP environment: Algorithm 2, evaluation, checkpoints, resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from agents.model.config import FinetuneConfig
from agents.run.evaluation import random_policy, run_episodes
from agents.run.finetuner import Finetuner
from drp_models.runtime.checkpoint import latest_checkpoint
from drp_models.runtime.run_folder import read_metrics

TINY = dict(preset="tiny", seq_len=6, replay_capacity=2000, episode_steps=25,
            eval_episode_steps=8, eval_episodes=1, log_every=10, train_every=10,
            warmup_updates=2)


def test_for_env_picks_benchmark_defaults():
    mw = FinetuneConfig.for_env("DRP/Reach-v0", "paper")
    dmc = FinetuneConfig.for_env("DRP/WalkerRun-v0", "paper")
    assert (mw.benchmark, mw.prefill, mw.intrinsic_weight, mw.batch_size, mw.rssm.free_nats) == (
        "metaworld", 5000, 1.0, 50, 0.0)
    assert (dmc.benchmark, dmc.prefill, dmc.intrinsic_weight, dmc.batch_size,
            dmc.rssm.free_nats) == (
        "dmcr", 1000, 0.1, 16, 1.0)
    assert (mw.rssm.deter, mw.rssm.stoch, mw.rssm.classes, mw.actor_units,
            mw.actor_layers) == (1024, 32, 32, 400, 4)
    small = FinetuneConfig.for_env("DRP/Reach-v0", "small", seq_len="12", amp="false")
    assert (small.rssm.deter, small.seq_len, small.performance.amp, small.horizon) == (
        200, 12, False, 15)
    assert FinetuneConfig.for_env("DRP/Reach-v0", "small", **{"rssm.deter": "64"}).rssm.deter == 64
    with pytest.raises(ValueError, match="unknown field of FinetuneConfig"):
        FinetuneConfig.for_env("DRP/Reach-v0", "small", nonsense=1)
    with pytest.raises(ValueError, match="unknown preset"):
        FinetuneConfig.for_env("DRP/Reach-v0", "huge")


def test_configs_saved_before_the_rssm_section_still_load():
    cfg = FinetuneConfig.for_env("DRP/WalkerRun-v0", "small")
    old = cfg.to_dict()
    rssm = old.pop("rssm")
    old.update({k: rssm[k] for k in ("deter", "hidden", "stoch", "classes", "kl_balance",
                                     "free_nats")})  # the flat fields of earlier versions
    assert FinetuneConfig.from_dict(old) == cfg
    assert FinetuneConfig.from_dict(cfg.to_dict()) == cfg


def test_run_episodes_scores_success_rate_for_metaworld():
    import gymnasium as gym

    env = gym.make("DRP/Reach-v0", max_episode_steps=5)
    out = run_episodes(env, random_policy(env.action_space, seed=0), episodes=2, seed=1_000_001)
    env.close()
    assert out["episodes"] == 2 and out["lengths"] == [5, 5]
    assert out["success_rate"] is not None and out["score"] == out["success_rate"]


def test_end_to_end_train_evaluate_resume(small_pretrained, tmp_path):
    logdir = tmp_path / "run"
    ft = Finetuner.from_env("DRP/Reach-v0", pretrained=small_pretrained, logdir=logdir, seed=1,
                            prefill=30, checkpoint_every=40, eval_every=10**6, **TINY)
    assert ft.env_steps == 0 and ft.config.seq_len == 6
    elus = [m for net in (ft.world_model, ft.behavior) for m in net.modules()
            if isinstance(m, torch.nn.ELU)]
    assert elus and all(m.inplace for m in elus)  # performance.inplace_activations, on by default
    out = ft.train(60, progress=False)
    # 30 prefill steps, then 2 warm-up updates and one update every 10 env steps
    assert out["env_steps"] == ft.env_steps == 60
    assert out["updates"] == ft.updates == 2 + 3
    assert out["episodes"] == 2  # 25-step episodes
    assert len(ft.replay) == 60 + 3  # every reset observation is stored too (is_first)
    result = ft.evaluate(1, video_path=tmp_path / "eval.mp4")
    assert result["episodes"] == 1 and result["lengths"] == [8]
    assert 0.0 <= result["score"] <= 1.0
    import cv2

    video = cv2.VideoCapture(str(tmp_path / "eval.mp4"))  # the episode's frames, upscaled 4x
    frames = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = video.read()
    video.release()
    assert ok and frame.shape == (256, 256, 3) and frames == result["lengths"][0] + 1
    metrics = read_metrics(logdir)
    keys = set().union(*metrics)
    assert {"train/return", "dae/loss_mae_ft", "dyn/loss_dyn_ft", "wm/loss_action",
            "behavior/actor_loss", "fps"} <= keys
    assert json.loads((logdir / "config.json").read_text())["variant"] == "drp"
    assert latest_checkpoint(logdir).name == "step-000000060.pt"
    ft.close()

    again = Finetuner.from_env("DRP/Reach-v0", pretrained=small_pretrained, logdir=logdir)
    assert (again.env_steps, again.updates, again.episodes) == (60, 5, 2)
    assert len(again.replay) == 63 and again.config.seq_len == 6
    for a, b in zip(ft.behavior.actor.parameters(), again.behavior.actor.parameters(),
                    strict=True):
        assert torch.equal(a.cpu(), b.cpu())
    again.train(70, progress=False)
    assert again.env_steps == 70 and again.updates == 6
    steps = [m["step"] for m in read_metrics(logdir) if "wm/loss_action" in m]
    assert steps == sorted(set(steps))  # no step logged twice across the resume
    again.close()
    viewer = Finetuner.load(logdir, with_replay=False)  # enough to evaluate the policy
    assert viewer.env_steps == 70 and len(viewer.replay) == 0
    assert viewer.evaluate(1)["lengths"] == [8]
    with pytest.raises(ValueError, match="with_replay=False"):
        viewer.save()
    viewer.close()
    with pytest.raises(ValueError, match="holds a run of"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=small_pretrained, logdir=logdir,
                           variant="mlp-adapter")


def test_resume_after_a_real_kill(small_pretrained, tmp_path):
    logdir = tmp_path / "killed"
    overrides = {**TINY, "prefill": 1000, "checkpoint_every": 15, "eval_every": 10**6}
    script = (
        "import torch; torch.set_num_threads(1)\n"
        "from agents.run.finetuner import Finetuner\n"
        f"ft = Finetuner.from_env('DRP/Reach-v0', pretrained={str(small_pretrained)!r}, "
        f"logdir={str(logdir)!r}, seed=1, **{overrides!r})\n"
        "ft.train(10**6, progress=False)\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            found = latest_checkpoint(logdir)
            if found is not None and int(found.stem.split("-")[1]) >= 30:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the training process ended early"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    found = latest_checkpoint(logdir)
    step = int(found.stem.split("-")[1])
    ft = Finetuner.from_env("DRP/Reach-v0", pretrained=small_pretrained, logdir=logdir)
    assert ft.env_steps == step >= 30 and step % 15 == 0
    # every step + the first reset + the reset after each episode that ended before the last step
    assert len(ft.replay) == step + 1 + (step - 1) // 25
    ft.train(step + 5, progress=False)
    assert ft.env_steps == step + 5
    ft.close()


def test_performance_switches_are_a_section_read_by_their_old_names_too():
    """How a run computes is FinetuneConfig.performance; ``amp=false`` (the top-level name of
    earlier versions, as in run folders they wrote) still sets it."""
    new = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", **{"performance.amp": "false"})
    old = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", amp="false", memory_check=False)
    assert not new.performance.amp and not old.performance.amp
    assert not old.performance.memory_check and new.performance.memory_check
    assert "amp" not in new.to_dict() and new.to_dict()["performance"]["amp"] is False
    stored = {k: v for k, v in old.to_dict().items() if k != "performance"}
    stored.update(old.to_dict()["performance"])  # a config.json of an earlier version
    assert FinetuneConfig.from_dict(stored) == old
    assert FinetuneConfig.from_dict(old.to_dict()) == old
