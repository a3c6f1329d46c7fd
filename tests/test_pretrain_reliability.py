"""Pre-training runs that never lose data: one process per run folder, SIGTERM saves, a damaged
checkpoint falls back (and the resume stays exact), resume arguments are checked, bad input is
one line."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from drp_envs.atomic import AtomicConfig
from drp_models.config import DAEConfig, ImageConfig, ModelConfig, RSSMConfig
from drp_models.data.extract import extract_corpus
from drp_models.data.video_io import write_video
from drp_models.pretrain import pretrain
from drp_models.pretrain_cli import main
from drp_models.pretrain_config import PretrainConfig
from drp_models.runtime.checkpoint import (
    CheckpointFallbackWarning,
    latest_checkpoint,
    load_checkpoint,
)
from drp_models.runtime.run_folder import read_metrics
from drp_models.runtime.run_lock import LOCK_FILE, RunLock, RunLockedError

REPO = Path(__file__).resolve().parents[1]
K, P = 4, 8
TINY = ["--set", f"dae.num_points={K}", "--set", f"dae.patch_size={P}", "--set", "dae.dim=16",
        "--set", "dae.depth=1", "--set", "dae.heads=2", "--set", "dae.decoder_dim=8",
        "--set", "dae.decoder_depth=1", "--set", "dae.decoder_heads=2",
        "--set", "rssm.deter=16", "--set", "rssm.hidden=16", "--set", "rssm.stoch=4",
        "--set", "rssm.classes=4", "--set", "image.cnn_depth=4"]


def tiny_model() -> ModelConfig:
    return ModelConfig(
        dae=DAEConfig(num_points=K, patch_size=P, dim=16, depth=1, heads=2, decoder_dim=8,
                      decoder_depth=1, decoder_heads=2),
        rssm=RSSMConfig(deter=16, hidden=16, stoch=4, classes=4),
        image=ImageConfig(cnn_depth=4),
    )


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """An atomic-action cache of three short videos of a moving square."""
    root = tmp_path_factory.mktemp("corpus")
    rng = np.random.default_rng(0)
    for i in range(3):
        video = np.zeros((16, 64, 64, 3), np.uint8)
        x, y = rng.integers(5, 30, 2)
        for t in range(16):
            video[t, y:y + 12, x + t:x + t + 12] = (200, 180, 40)
        write_video(root / "videos" / f"v{i}.mp4", video)
    extract_corpus(root / "videos", root / "cache", config=AtomicConfig(num_points=K,
                   patch_size=P), min_frames=8, progress=False)
    return root / "cache"


def config(cache: Path, **overrides) -> PretrainConfig:
    kwargs = dict(model=tiny_model(), data=str(cache), seq_len=8, batch_size=2, steps=6,
                  log_every=1, save_every=3, progress=False, schedule="joint")
    return PretrainConfig(**{**kwargs, **overrides})


def _one_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def test_damaged_checkpoint_falls_back_and_the_resume_stays_exact(cache, tmp_path):
    straight = tmp_path / "straight"
    pretrain(config(cache, steps=9), straight)
    run = tmp_path / "run"
    pretrain(config(cache), run)  # checkpoints at steps 3 and 6
    newest = run / "checkpoints" / "step-000000006.pt"
    newest.write_bytes(newest.read_bytes()[:1000])
    with pytest.warns(CheckpointFallbackWarning, match=r"step-000000006\.pt is unreadable.*moved "
                      r"aside to step-000000006\.pt\.corrupt"):
        pretrain(config(cache, steps=9), run)  # resumes from step 3
    assert (run / "checkpoints" / "step-000000006.pt.corrupt").is_file()
    entries, expected = read_metrics(run), read_metrics(straight)
    assert [e["step"] for e in entries] == list(range(1, 10))
    assert [e["pretrain/loss"] for e in entries] == [e["pretrain/loss"] for e in expected]
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["torch_threads"] == torch.get_num_threads()
    assert recorded["resume_changes"] == [{"step": 3, "field": "steps", "from": 6, "to": 9}]


def test_resume_with_other_hyperparameters_lists_them(cache, tmp_path):
    pretrain(config(cache, steps=3), tmp_path / "run")
    with pytest.raises(ValueError, match=r"batch_size: run 2, given 3; lr: run 0\.0003, given "
                       r"0\.5"):
        pretrain(config(cache, steps=4, lr=0.5, batch_size=3), tmp_path / "run")
    state = load_checkpoint(latest_checkpoint(tmp_path / "run"))
    assert state["step"] == 3 and state["pretrain_config"]["lr"] == 3e-4
    assert json.loads((tmp_path / "run" / "config.json").read_text())["lr"] == 3e-4


def test_a_held_run_folder_is_refused(cache, tmp_path):
    with RunLock(tmp_path / "run"):
        proc = subprocess.run(
            [sys.executable, "-m", "agents.apps.cli", "pretrain", "--data", str(cache), "--logdir",
             str(tmp_path / "run"), "--steps", "2", "--seq-len", "8", "--quiet", *TINY],
            cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True,
            text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert f"is in use by pid {os.getpid()}" in _one_line(proc.stderr)


def test_sigterm_saves_the_step_and_a_second_run_is_refused(cache, tmp_path):
    run = tmp_path / "run"
    args = ["--data", str(cache), "--logdir", str(run), "--seq-len", "8", "--batch-size", "2",
            "--schedule", "joint", "--log-every", "1", "--save-every", "100000", "--quiet",
            *TINY]
    proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "pretrain", *args, "--steps",
                             "100000"], cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while len(read_metrics(run)) < 3:
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "no training step within 120 s"
            time.sleep(0.05)
        with pytest.raises(RunLockedError, match=f"in use by pid {proc.pid}"):
            pretrain(config(cache), run)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "stopped by SIGTERM after saving a checkpoint" in _one_line(err)
    saved = load_checkpoint(latest_checkpoint(run))
    assert saved["step"] == read_metrics(run)[-1]["step"] >= 3  # the step reached, saved
    assert not (run / "pretrained").exists()  # not finished: no final weights
    assert main([*args, "--steps", str(saved["step"] + 2)]) == 0  # and it resumes
    assert [e["step"] for e in read_metrics(run)] == list(range(1, saved["step"] + 3))
    assert (run / LOCK_FILE).is_file()


@pytest.mark.parametrize("extra, needle", [
    (["--set", "rssm.deter=1.5"], "--set rssm.deter=1.5: expected int, got float"),
    (["--set", "x.y.z=1"], "--set x.y.z: the section must be dae, rssm or image"),
    (["--set", "rssm=3"], "--set rssm: unknown field"),
    (["--device", "bogus"], "unknown device 'bogus'"),
])
def test_bad_input_is_one_line(cache, tmp_path, capsys, extra, needle):
    assert main(["--data", str(cache), "--logdir", str(tmp_path / "r"), "--steps", "1",
                 "--quiet", *TINY, *extra]) == 2
    assert needle in _one_line(capsys.readouterr().err)


def test_a_finetune_folder_is_not_a_pretrain_logdir(cache, tmp_path, capsys):
    folder = tmp_path / "ft"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"env_id": "DRP/Reach-v0", "finetune": {}}))
    assert main(["--data", str(cache), "--logdir", str(folder), "--steps", "1", "--quiet",
                 *TINY]) == 2
    assert "is a fine-tuning run folder" in _one_line(capsys.readouterr().err)
    assert json.loads((folder / "config.json").read_text())["finetune"] == {}  # left as it was
