"""Pre-training (Algorithm 1): run folder, resume (extension and a real SIGKILL), DDP, CLI."""

import argparse
import contextlib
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
from drp_models.config import DAEConfig, ImageConfig, ModelConfig, RSSMConfig, config_to_dict
from drp_models.data.extract import extract_corpus
from drp_models.data.video_io import write_video
from drp_models.pretrain import pretrain
from drp_models.pretrain_cli import add_command, config_from_args, main
from drp_models.pretrain_config import PretrainConfig, PretrainPerformance, stages_at
from drp_models.pretrained import load_pretrained
from drp_models.runtime.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from drp_models.runtime.device import cpu_bf16_supported
from drp_models.runtime.run_folder import read_metrics

REPO = Path(__file__).resolve().parents[1]
K, P = 4, 8
TINY_ARGS = [
    "--preset", "small",
    "--set", f"dae.num_points={K}", "--set", f"dae.patch_size={P}", "--set", "dae.dim=32",
    "--set", "dae.depth=1", "--set", "dae.heads=2", "--set", "dae.decoder_dim=16",
    "--set", "dae.decoder_depth=1", "--set", "dae.decoder_heads=2",
    "--set", "rssm.deter=32", "--set", "rssm.hidden=32", "--set", "rssm.stoch=4",
    "--set", "rssm.classes=4", "--set", "image.cnn_depth=4",
]


def tiny_model() -> ModelConfig:
    """The small preset shrunk further so that a test step takes milliseconds (TINY_ARGS)."""
    return ModelConfig(
        dae=DAEConfig(num_points=K, patch_size=P, dim=32, depth=1, heads=2, decoder_dim=16,
                      decoder_depth=1, decoder_heads=2),
        rssm=RSSMConfig(deter=32, hidden=32, stoch=4, classes=4),
        image=ImageConfig(cnn_depth=4),
    )


def run_config(data, **overrides) -> PretrainConfig:
    kwargs = dict(model=tiny_model(), data=str(data), seq_len=8, batch_size=2, steps=6,
                  log_every=1, save_every=3, progress=False, schedule="joint")
    kwargs.update(overrides)
    return PretrainConfig(**kwargs)


def _moving_squares(path: Path, frames: int, rng: np.random.Generator) -> None:
    video = np.empty((frames, 64, 64, 3), np.uint8)
    video[:] = rng.integers(0, 60, 3)
    x, y = rng.uniform(8, 40, 2)
    vx, vy = rng.uniform(-1.5, 1.5, 2)
    color = rng.integers(120, 255, 3)
    for t in range(frames):
        xi, yi = int(x) % 48, int(y) % 48
        video[t, yi:yi + 14, xi:xi + 14] = color
        video[t, yi + 3:yi + 6, xi + 3:xi + 10] = 255 - color
        x, y = x + vx, y + vy
    write_video(path, video)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> tuple[Path, Path]:
    """(raw video folder, its atomic-action cache): 4 synthetic videos of moving squares."""
    root = tmp_path_factory.mktemp("corpus")
    rng = np.random.default_rng(0)
    for i in range(4):
        _moving_squares(root / "videos" / f"squares-{i}.mp4", 24, rng)
    cache = root / "cache"
    extract_corpus(root / "videos", cache, config=AtomicConfig(num_points=K, patch_size=P),
                   min_frames=8, progress=False)
    return root / "videos", cache


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def test_pretrain_from_raw_videos_writes_the_run_folder(corpus, tmp_path):
    videos, _ = corpus
    logdir = tmp_path / "run"
    cfg = run_config(videos, schedule="sequential", deconstruct_fraction=0.5,
                     cache_dir=str(tmp_path / "atomic"))
    out = pretrain(cfg, logdir)
    assert out == logdir / "pretrained"
    assert (tmp_path / "atomic" / "meta.json").is_file()  # raw videos were extracted first
    entries = read_metrics(logdir)
    assert [e["step"] for e in entries] == [1, 2, 3, 4, 5, 6]
    # sequential schedule: L_MAE only, then L_dyn only
    assert [e["pretrain/stage_recompose"] for e in entries] == [0, 0, 0, 1, 1, 1]
    assert "pretrain/mae_loss" in entries[0] and "pretrain/dyn_loss" not in entries[0]
    assert "pretrain/dyn_loss" in entries[-1]
    assert [s for s, _ in list_checkpoints(logdir)] == [3, 6]
    assert json.loads((logdir / "config.json").read_text())["model"] == config_to_dict(
        tiny_model())
    assert list(logdir.glob("events.out.tfevents.*"))
    import cv2

    curves = cv2.imread(str(logdir / "losses.png"))  # a real picture, with the run's curves
    assert curves is not None and curves.shape[0] > 200 and curves.shape[1] > 300
    assert len(np.unique(curves.reshape(-1, 3), axis=0)) > 10  # more than a blank canvas
    model = load_pretrained(out, device="cpu")
    final = load_checkpoint(latest_checkpoint(logdir))
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, final["model"][name]), name
    assert stages_at(cfg, tiny_model(), 2) == ("deconstruct",)
    assert stages_at(cfg, tiny_model(), 3) == ("recompose",)


def test_extending_a_run_continues_it_exactly(corpus, tmp_path):
    _, cache = corpus
    pretrain(run_config(cache, steps=4), tmp_path / "a")
    pretrain(run_config(cache, steps=7), tmp_path / "a")  # same logdir: resume at step 4
    pretrain(run_config(cache, steps=7), tmp_path / "b")  # one uninterrupted run
    a, b = read_metrics(tmp_path / "a"), read_metrics(tmp_path / "b")
    assert [e["step"] for e in a] == list(range(1, 8))
    for ea, eb in zip(a, b, strict=True):
        assert ea["pretrain/loss"] == eb["pretrain/loss"], ea["step"]
    wa = load_pretrained(tmp_path / "a" / "pretrained", device="cpu").state_dict()
    wb = load_pretrained(tmp_path / "b" / "pretrained", device="cpu").state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_killed_run_resumes_from_its_checkpoint(corpus, tmp_path):
    _, cache = corpus
    logdir = tmp_path / "killed"
    args = ["--data", str(cache), "--logdir", str(logdir), "--seq-len", "8", "--batch-size", "2",
            "--schedule", "joint", "--log-every", "1", "--save-every", "5", "--quiet", *TINY_ARGS]
    proc = subprocess.Popen([sys.executable, "-m", "drp_models.pretrain", *args, "--steps", "5000"],
                            cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 90
    while latest_checkpoint(logdir) is None:
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "no checkpoint within 90 s"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = time.time()
    saved_step = int(load_checkpoint(latest_checkpoint(logdir))["step"])
    assert saved_step >= 5 and saved_step < 5000
    assert main([*args, "--steps", str(saved_step + 3)]) == 0
    entries = read_metrics(logdir)
    steps = [e["step"] for e in entries]
    assert steps == list(range(1, saved_step + 4))  # continued, no step repeated or lost
    assert all(e["time"] < killed_at for e in entries if e["step"] <= saved_step)
    assert all(e["time"] > killed_at for e in entries if e["step"] > saved_step)
    assert load_checkpoint(latest_checkpoint(logdir))["step"] == saved_step + 3


def test_two_process_ddp_run_keeps_parameters_in_sync(corpus, tmp_path):
    _, cache = corpus
    logdir = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
           "-m", "drp_models.pretrain", "--data", str(cache), "--logdir", str(logdir),
           "--steps", "4", "--save-every", "2", "--log-every", "1", "--seq-len", "8",
           "--batch-size", "2", "--schedule", "joint", "--quiet", *TINY_ARGS]
    done = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, timeout=110)
    assert done.returncode == 0, done.stderr.decode()[-3000:]
    assert [e["step"] for e in read_metrics(logdir)] == [1, 2, 3, 4]  # rank 0 alone logs
    state = load_checkpoint(latest_checkpoint(logdir))
    assert state["world_size"] == 2 and state["step"] == 4
    first, second = state["ranks"]
    assert first["param_checksum"] == second["param_checksum"]
    assert first["sampler"] != second["sampler"]  # each rank draws its own clip stream
    assert (logdir / "pretrained" / "model.safetensors").is_file()


@pytest.mark.parametrize("cpu_bf16", [False, True], ids=["float32", "cpu-bf16"])
def test_both_losses_fall_on_a_tiny_corpus(corpus, tmp_path, cpu_bf16):
    _, cache = corpus
    pretrain(run_config(cache, steps=40, lr=2e-3, save_every=40,
                        performance=PretrainPerformance(cpu_bf16=cpu_bf16)),
             tmp_path / "r")
    entries = read_metrics(tmp_path / "r")
    # -ln p(o|z) of a unit-variance Gaussian has the floor 0.5 ln(2 pi) per pixel value
    floors = {"pretrain/mae_loss": 0.0, "pretrain/dyn_loss": 64 * 64 * 3 * 0.5 * np.log(2 * np.pi)}
    for name, floor in floors.items():
        values = np.array([e[name] for e in entries]) - floor
        assert values[-8:].mean() < 0.7 * values[:8].mean(), name


def test_the_losses_autocast_as_amp_and_cpu_bf16_say():
    cpu = torch.device("cpu")
    native = cpu_bf16_supported()
    for amp, cpu_bf16, expected in [(True, False, False), (False, True, False),
                                    (True, True, native)]:
        speed = PretrainPerformance(amp=amp, cpu_bf16=cpu_bf16)
        with PretrainConfig(performance=speed).autocast(cpu):
            assert torch.is_autocast_enabled("cpu") == expected, (amp, cpu_bf16)
            y = torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3))
            assert y.dtype == (torch.bfloat16 if expected else torch.float32)


def test_decode_fraction_defaults_to_the_presets_and_takes_a_given_value():
    assert PretrainConfig(preset="small").decode_fraction == 0.25
    assert PretrainConfig(preset="paper").decode_fraction == 1.0
    assert PretrainConfig(preset="small", decode_fraction=1.0).decode_fraction == 1.0
    assert PretrainConfig(preset="small").to_dict()["decode_fraction"] == 0.25
    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers(dest="command"))
    given = parser.parse_args(["pretrain", "--data", "d", "--logdir", "l",
                               "--decode-fraction", "1.0"])
    assert config_from_args(given).decode_fraction == 1.0
    default = parser.parse_args(["pretrain", "--data", "d", "--logdir", "l"])
    assert config_from_args(default).decode_fraction == 0.25
    with pytest.raises(ValueError, match="decode_fraction must be in"):
        PretrainConfig(decode_fraction=0.0)


def test_cli_builds_the_config_and_rejects_bad_input(corpus, tmp_path, capsys):
    _, cache = corpus
    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["pretrain", "--data", str(cache), "--logdir", str(tmp_path / "x"),
                              "--steps", "3", *TINY_ARGS])
    assert args.func is not None
    cfg = config_from_args(args)
    assert cfg.model == tiny_model() and cfg.steps == 3 and cfg.batch_size == 16
    ablated = parser.parse_args(["pretrain", "--data", "d", "--logdir", "l", "--ablation",
                                 "action-free", "--ablation", "no-coord-emb", "--ablation",
                                 "global-flow"])
    model = config_from_args(ablated).model
    assert model.action_source == "none" and not model.dae.use_coord_emb
    assert model.dae.global_flow and model.dae.num_points == 1
    with pytest.raises(SystemExit):
        parser.parse_args(["pretrain", "--data", "d", "--logdir", "l", "--ablation", "nope"])
    assert main(["--data", str(tmp_path / "missing"), "--logdir", str(tmp_path / "y")]) == 2
    assert "does not exist" in capsys.readouterr().err
    # the cache holds K=4 tokens of 8 x 8, the default small preset wants 16 of 16 x 16
    with pytest.raises(ValueError, match=r"tokens per frame: cache 4 vs model 16"):
        pretrain(PretrainConfig(data=str(cache), seq_len=8, steps=1, progress=False),
                 tmp_path / "z")
    with pytest.raises(ValueError, match="schedule must be one of"):
        PretrainConfig(schedule="alternating")


def test_model_card_names_what_differs_from_the_preset():
    from drp_models.config import apply_ablation, get_preset
    from drp_models.pretrain_report import model_card

    plain = model_card(PretrainConfig(preset="small", data="d"), 10, {})
    assert "changed from the preset: none" in plain
    ipv = apply_ablation(apply_ablation(get_preset("small"), "action-free"), "context")
    card = model_card(PretrainConfig(preset="small", data="d", model=ipv), 10, {})
    assert "action_source: 'mat' -> 'none'" in card and "context: False -> True" in card


def test_the_speed_switches_are_the_section_performance_on_the_command_line_too():
    import argparse

    from drp_models.pretrain_cli import add_command, config_from_args

    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers())
    args = parser.parse_args(["pretrain", "--data", "d", "--logdir", "r", "--no-amp",
                              "--no-inplace-activations", "--steps", "7"])
    cfg = config_from_args(args)
    assert cfg.steps == 7
    assert cfg.performance == PretrainPerformance(amp=False, inplace_activations=False)
    assert "amp" not in cfg.to_dict() and cfg.to_dict()["performance"]["amp"] is False


def test_a_config_of_an_earlier_version_reads_its_top_level_switches_into_the_section():
    from drp_models.pretrain_config import resume_changes

    cfg = PretrainConfig(data="d", performance=PretrainPerformance(cpu_bf16=False))
    legacy = {k: v for k, v in cfg.to_dict().items() if k != "performance"}
    legacy.update(cfg.to_dict()["performance"])  # the switches at the top, as runs saved them
    assert PretrainConfig.from_dict(legacy).to_dict() == cfg.to_dict()
    resumed = PretrainConfig(data="d", steps=9)  # cpu_bf16 back on, more steps
    assert resume_changes(legacy, resumed, Path("r")) == {
        "performance.cpu_bf16": (False, True), "steps": (600_000, 9)}
    with pytest.raises(ValueError, match=r"performance\.fused_adam: run False, given True"):
        resume_changes({**legacy, "fused_adam": False}, resumed, Path("r"))
    with pytest.raises(ValueError, match=r"unknown keys \['performance\.nope'\]"):
        PretrainConfig.from_dict({**cfg.to_dict(), "performance": {"nope": 1}})


def _split_cache(cache: Path, folder: Path) -> Path:
    """A copy of the 4-video cache with a split.json: squares-0 and -1 trained on, -2 a held-out
    episode, -3 a held-out source."""
    import shutil

    from drp_models.data.split import CorpusSplit, write_split

    copy = folder / "cache"
    shutil.copytree(cache, copy)
    write_split(copy, CorpusSplit(seed=0, held_out_bodies=("b",), held_out_sources=("s",),
                                  train=("squares-0", "squares-1"),
                                  held_out_episodes=("squares-2",),
                                  held_out_sources_videos=("squares-3",)))
    return copy


def test_a_split_corpus_trains_on_its_training_videos_and_validates_on_the_held_out(corpus,
                                                                                  tmp_path):
    from drp_models.data.sampler import ClipSampler
    from drp_models.pretrain_validation import VALIDATION_METRICS, VALIDATION_PARTS
    from drp_models.pretrained import read_pretrained

    cache = _split_cache(corpus[1], tmp_path)
    drawn = ClipSampler(cache, seq_len=8, videos=("squares-0", "squares-1"))
    ids = {drawn.ids[int(v)] for v in drawn.sample(64)["video_index"]}
    assert ids == {"squares-0", "squares-1"}
    with pytest.raises(ValueError, match="none of the 1 videos to draw"):
        ClipSampler(cache, seq_len=8, videos=("other",))

    out = pretrain(run_config(cache, validate_every=3, validate_clips=4), tmp_path / "run")
    entries = read_metrics(tmp_path / "run")
    passes = [e for e in entries if any(k.startswith("validation/") for k in e)]
    assert [e["step"] for e in passes] == [0, 3, 6]
    for entry in passes:
        assert {f"validation/{p}/{m}" for p in VALIDATION_PARTS for m in VALIDATION_METRICS} \
            <= set(entry)
        for part in VALIDATION_PARTS:
            error = entry[f"validation/{part}/image_error"]
            assert 0 < error < entry[f"validation/{part}/image_nll"]
    taken = read_pretrained(out).extra["taken_at"]
    assert taken["step"] == 6 and taken["validation"] == {
        k: v for k, v in passes[-1].items() if k.startswith("validation/")}
    card = (out / "model_card.md").read_text()
    assert "## Validation at step 6" in card and "held out sources / train" in card

    # the validation passes leave the run's random streams alone: the same training losses
    plain = pretrain(run_config(cache, validate_every=0), tmp_path / "plain")
    losses = [e["pretrain/loss"] for e in entries if "pretrain/loss" in e]
    assert losses == [e["pretrain/loss"] for e in read_metrics(tmp_path / "plain")]
    assert "taken_at" in read_pretrained(plain).extra
    assert "Validation" not in (plain / "model_card.md").read_text()


def test_validation_passes_see_the_same_windows_and_give_the_same_losses(corpus, tmp_path):
    from drp_models.data.sampler import ClipSampler
    from drp_models.data.split import read_split
    from drp_models.model import DRPModel
    from drp_models.pretrain_validation import validation_losses, validation_windows

    cache = _split_cache(corpus[1], tmp_path)
    sampler = ClipSampler(cache, seq_len=8)
    windows = validation_windows(sampler, read_split(cache), clips=5, seed=3)
    assert windows == validation_windows(sampler, read_split(cache), clips=5, seed=3)
    assert {len(w) for w in windows.parts.values()} == {5}
    held = {sampler.ids[v] for v, _ in windows.parts["held_out_sources"]}
    assert held == {"squares-3"}
    torch.manual_seed(0)
    model = DRPModel(tiny_model()).train()
    cpu = torch.device("cpu")
    args = (model, sampler, windows, 2, 0, cpu, contextlib.nullcontext)
    before = torch.random.get_rng_state()
    first = validation_losses(*args)
    assert torch.equal(torch.random.get_rng_state(), before) and model.training
    assert validation_losses(*args) == first


def test_snapshots_are_bundles_of_their_steps(corpus, tmp_path):
    from drp_models.pretrain import snapshot_folder
    from drp_models.pretrained import read_pretrained

    run = tmp_path / "run"
    pretrain(run_config(corpus[1], steps=6, snapshot_every=2), run)
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == [
        snapshot_folder(run, s).name for s in (2, 4)]  # the last step is the final bundle
    snap = snapshot_folder(run, 4)
    assert read_pretrained(snap).extra["taken_at"]["step"] == 4
    assert "taken at step 4: a snapshot (every 2 steps)" in (snap / "model_card.md").read_text()
    final, at_four = load_pretrained(run / "pretrained"), load_pretrained(snap)
    assert set(final.state_dict()) == set(at_four.state_dict())
    assert any(not torch.equal(final.state_dict()[k], at_four.state_dict()[k])
               for k in final.state_dict())
