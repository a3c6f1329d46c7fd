"""Bad input never costs a run: every ``drp`` subcommand, given a table of bad inputs (config
values out of range, output paths that are files or lie under one, input folders that are not
what the command reads, damaged caches), exits non-zero with exactly one line on stderr that
starts with the command, no traceback, and nothing written or changed on disk; ``--quiet``
silences progress, never errors or warnings. And one run per folder inside a process too: a
second run on a folder a live run holds is refused (or takes it over explicitly)."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.apps.cli import build_parser, main
from drp_envs.atomic import AtomicConfig
from drp_models.data.extract import extract_corpus
from drp_models.data.shards import META_FILE, SHARD_GLOB
from drp_models.data.video_io import write_video

REPO = Path(__file__).resolve().parents[1]
K, P = 4, 8
TINY_MODEL = [f"--set={k}" for k in (
    f"dae.num_points={K}", f"dae.patch_size={P}", "dae.dim=16", "dae.depth=1", "dae.heads=2",
    "dae.decoder_dim=8", "dae.decoder_depth=1", "dae.decoder_heads=2", "rssm.deter=16",
    "rssm.hidden=16", "rssm.stoch=4", "rssm.classes=4", "image.cnn_depth=4")]


def moving_square(frames: int = 12, seed: int = 0) -> np.ndarray:
    video = np.zeros((frames, 64, 64, 3), np.uint8)
    x, y = np.random.default_rng(seed).integers(5, 30, 2)
    for t in range(frames):
        video[t, y:y + 12, x + t:x + t + 12] = (200, 180, 40)
    return video


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    """A workspace of inputs good and bad: a file, videos, a cache, folders that are not
    caches, a damaged cache, a cache of another format, a folder of unreadable videos."""
    root = tmp_path_factory.mktemp("ws")
    (root / "afile").write_text("not a folder")
    for i in range(2):
        write_video(root / "videos" / f"v{i}.mp4", moving_square(seed=i))
    extract_corpus(root / "videos", root / "cache", config=AtomicConfig(num_points=K,
                   patch_size=P), min_frames=8, progress=False)
    (root / "foreign").mkdir()
    (root / "foreign" / META_FILE).write_text(json.dumps({"name": "something else"}))
    (root / "notjson").mkdir()
    (root / "notjson" / META_FILE).write_text("{not json")
    meta = json.loads((root / "cache" / META_FILE).read_text())
    (root / "oldformat").mkdir()
    (root / "oldformat" / META_FILE).write_text(json.dumps({**meta, "format_version": 0}))
    (root / "truncated").mkdir()
    (root / "truncated" / META_FILE).write_text(json.dumps(meta))
    shard = next((root / "cache").glob(SHARD_GLOB))
    (root / "truncated" / shard.name).write_bytes(shard.read_bytes()[:3000])
    (root / "unreadable").mkdir()
    (root / "unreadable" / "empty.mp4").write_bytes(b"")
    (root / "afolder").mkdir()
    return root


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under ``root`` with its size and modification time."""
    return {str(p.relative_to(root)): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*"))}


FT = ["finetune", "--env", "DRP/Reach-v0", "--variant", "scratch", "--preset", "tiny",
      "--steps", "5", "--quiet", "--logdir", "{ws}/ft"]
PT = ["pretrain", "--data", "{ws}/cache", "--logdir", "{ws}/pt", "--steps", "1", "--seq-len",
      "8", "--quiet", *TINY_MODEL]
VIS = ["visualize", "--checkpoint", "drp-small-sim", "--seq-len", "8", "--context", "2"]
CASES = [
    # preview
    (["preview", "--env", "DRP/Reach-v0", "--out", "{ws}/afile"], "is a file"),
    (["preview", "--env", "DRP/Reach-v0", "--out", "{ws}/afile/sub"], "lies under"),
    (["preview", "--env", "DRP/Nope-v0", "--out", "{ws}/p"], "unknown env id"),
    (["preview", "--env", "DRP/Reach-v0", "--out", "{ws}/p", "--steps", "0"], "--steps"),
    # extract
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/afile"], "--out {ws}/afile is a file"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/afile/sub"], "lies under {ws}/afile"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/foreign"], "foreign/meta.json is not"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/notjson"], "notjson/meta.json is unr"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/oldformat"], "format version 0"),
    (["extract", "--data", "{ws}/absent", "--out", "{ws}/x"], "not found"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/x", "--num-points", "0"], "num_points"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/x", "--patch-size", "128"], "patch_size"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/x", "--mode", "bogus"], "--mode"),
    (["extract", "--data", "{ws}/videos", "--out", "{ws}/x", "--shard", "3"], "shard"),
    # videos
    (["videos", "--out", "{ws}/afile", "--per-source", "1"], "{ws}/afile is a file"),
    (["videos", "--out", "{ws}/afile/sub", "--per-source", "1"], "lies under {ws}/afile"),
    (["videos", "--out", "{ws}/v", "--per-source", "0"], "videos_per_source"),
    # pretrain
    ([*PT[:3], "--logdir", "{ws}/afile", *PT[5:]], "--logdir {ws}/afile is a file"),
    ([*PT[:3], "--logdir", "{ws}/afile/sub", *PT[5:]], "lies under {ws}/afile"),
    (["pretrain", "--data", "{ws}/absent", *PT[3:]], "absent does not exist"),
    (["pretrain", "--data", "{ws}/foreign", *PT[3:]], "foreign/meta.json is not the meta.json"),
    (["pretrain", "--data", "{ws}/notjson", *PT[3:]], "notjson/meta.json is unreadable"),
    (["pretrain", "--data", "{ws}/oldformat", *PT[3:]], "format version 0"),
    (["pretrain", "--data", "{ws}/truncated", *PT[3:]], "re-run `drp extract`"),
    (["pretrain", "--data", "{ws}/videos", "--cache-dir", "{ws}/afile", *PT[3:]], "--cache-dir"),
    ([*PT, "--grad-clip", "-1"], "PretrainConfig.grad_clip must be > 0"),
    ([*PT, "--seed", "-1"], "PretrainConfig.seed must be >= 0"),
    ([*PT, "--steps", "0"], "PretrainConfig.steps must be >= 1"),
    ([*PT, "--batch-size", "2.5"], "--batch-size"),
    ([*PT, "--set", "kl_weight=-1"], "ModelConfig.kl_weight must be >= 0"),
    ([*PT, "--set", "dae.dim=2.5"], "dae.dim=2.5: expected int"),
    ([*PT, "--set", "rssm.deter=0"], "RSSMConfig.deter must be >= 1"),
    ([*PT[:-len(TINY_MODEL)]], "does not fit the model"),
    # visualize
    ([*VIS, "--data", "{ws}/cache", "--out", "{ws}/afile"], "--out {ws}/afile is a file"),
    ([*VIS, "--data", "{ws}/cache", "--out", "{ws}/afile/sub"], "lies under {ws}/afile"),
    ([*VIS, "--data", "{ws}/foreign", "--out", "{ws}/vis"], "foreign/meta.json is not"),
    ([*VIS, "--data", "{ws}/truncated", "--out", "{ws}/vis"], "re-run `drp extract`"),
    ([*VIS, "--data", "{ws}/absent", "--out", "{ws}/vis"], "does not exist"),
    (["visualize", "--checkpoint", "{ws}/nope", "--data", "{ws}/cache", "--out", "{ws}/vis"],
     "nope"),
    # demo
    (["demo", "--steps", "-5", "--out", "{ws}/demo"], "--steps must be >= 1"),
    (["demo", "--out", "{ws}/afile"], "is a file"),
    (["demo", "--out", "{ws}/afile/sub"], "lies under {ws}/afile"),
    # finetune
    ([*FT[:-1], "{ws}/afile"], "--logdir {ws}/afile is a file"),
    ([*FT[:-1], "{ws}/afile/sub"], "--logdir {ws}/afile/sub lies under {ws}/afile"),
    ([*FT, "--set", "grad_clip=-1"], "FinetuneConfig.grad_clip must be > 0"),
    ([*FT, "--set", "beta_s=-1"], "FinetuneConfig.beta_s must be >= 0"),
    ([*FT, "--set", "batch_size=2.7"], "batch_size=2.7: expected int"),
    ([*FT, "--set", "seq_len=4.5"], "seq_len=4.5: expected int"),
    ([*FT, "--set", "rssm.deter=0"], "RSSMConfig.deter must be >= 1"),
    ([*FT, "--set", "discount=1.5"], "FinetuneConfig.discount must be in [0, 1]"),
    ([*FT, "--set", "z_grad=sideways"], "FinetuneConfig.z_grad must be one of"),
    ([*FT, "--set", "episode_steps=0"], "episode_steps must be >= 1"),
    ([*FT, "--set", "nope=1"], "unknown field"),
    ([*FT, "--seed", "-1"], "--seed must be >= 0"),
    ([*FT, "--num-envs", "0"], "--num-envs must be >= 1"),
    ([*FT, "--steps", "many"], "--steps"),
    (["finetune", "--env", "DRP/Nope-v0", *FT[3:]], "unknown environment"),
    (["finetune", "--env", "DRP/Reach-v0", "--pretrained", "{ws}/nope", "--steps", "5",
      "--logdir", "{ws}/ft"], "nope"),
    # eval
    (["eval", "--checkpoint", "{ws}/nope"], "no checkpoint"),
    (["eval", "--random", "--env", "DRP/Reach-v0", "--video", "{ws}/afolder"],
     "--video {ws}/afolder is a folder"),
    (["eval", "--random", "--env", "DRP/Reach-v0", "--video", "{ws}/afile/e.mp4"], "lies under"),
    (["eval", "--random", "--env", "DRP/Reach-v0", "--video", "{ws}/novideo"], "video suffix"),
    (["eval", "--random", "--env", "DRP/Reach-v0", "--episodes", "0"], "--episodes"),
    (["eval", "--random", "--env", "DRP/Nope-v0"], "unknown environment"),
    # plot
    (["plot", "{ws}/absent", "--out", "{ws}/c.png"], "absent"),
    (["plot", "{ws}/cache", "--out", "{ws}/afolder"], "--out {ws}/afolder is a folder"),
    (["plot", "{ws}/cache", "--out", "{ws}/afile/c.png"], "lies under {ws}/afile"),
]


def _fill(items, ws: Path) -> list[str]:
    return [item.format(ws=ws) for item in items]


def test_every_subcommand_is_in_the_sweep():
    parser = build_parser()
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(actions[0].choices) == {argv[0] for argv, _ in CASES}


@pytest.mark.parametrize("argv, needle", CASES,
                         ids=[f"{i:02d}-{argv[0]}" for i, (argv, _) in enumerate(CASES)])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(ws, argv, needle, capsys, monkeypatch):
    monkeypatch.chdir(ws)  # a stray relative write would show in the snapshot too
    before = snapshot(ws)
    try:
        code = main(_fill(argv, ws))
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"drp {argv[0]}: error: "), lines[0]
    assert needle.format(ws=ws) in lines[0]
    assert "Traceback" not in err
    assert snapshot(ws) == before  # nothing half-written, nothing changed


def test_extract_quiet_on_unreadable_videos_still_says_why(ws, capsys, tmp_path):
    out = tmp_path / "cache"
    assert main(["extract", "--data", str(ws / "unreadable"), "--out", str(out),
                 "--quiet"]) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1, captured.err
    assert lines[0].startswith("drp extract: error: ") and "none of its 1 videos" in lines[0]
    assert "empty.mp4" in lines[0] and "report.json" in lines[0]
    assert not list(out.glob(SHARD_GLOB))  # no shard a later run would take as finished


def _drp(*argv: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *argv], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_extract_quiet_warns_about_some_unreadable_videos_in_a_real_process(ws, tmp_path):
    data = tmp_path / "mixed"
    data.mkdir()
    (data / "good.mp4").write_bytes((ws / "videos" / "v0.mp4").read_bytes())
    (data / "bad.mp4").write_bytes(b"")
    proc = _drp("extract", "--data", str(data), "--out", str(tmp_path / "cache"), "--quiet",
                "--num-points", str(K), "--patch-size", str(P), "--min-frames", "8")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # --quiet: no progress, no summary
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("drp: warning: "), proc.stderr
    assert "1 of 2 videos could not be read" in lines[0] and "bad" in lines[0]


@pytest.mark.parametrize("argv, needle", [
    (["finetune", "--env", "DRP/Reach-v0", "--variant", "scratch", "--steps", "5",
      "--logdir", "{ws}/afile/run"], "lies under {ws}/afile"),
    (["pretrain", "--data", "{ws}/truncated", "--logdir", "{ws}/pt", "--steps", "1",
      *TINY_MODEL], "is unreadable (BadZipFile"),
])
def test_a_real_process_prints_one_line_and_no_traceback(ws, argv, needle):
    before = snapshot(ws)
    proc = _drp(*_fill(argv, ws))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"drp {argv[0]}: error: "), proc.stderr
    assert needle.format(ws=ws) in lines[0] and "Traceback" not in proc.stderr
    assert snapshot(ws) == before


# ------------------------------------------------------------- one run per folder, in a process
RUN = dict(variant="scratch", preset="tiny", seq_len=4, prefill=6, warmup_updates=1,
           episode_steps=10, eval_episode_steps=5, eval_every=10**6, eval_video=False,
           checkpoint_every=10**6, log_every=4, memory_check=False)


def test_a_second_finetuner_on_a_held_folder_is_refused_and_overwrites_nothing(tmp_path):
    from agents.run.finetuner import Finetuner
    from drp_models.runtime.run_lock import RunLockedError

    logdir = tmp_path / "run"
    first = Finetuner.from_env("DRP/Reach-v0", logdir=logdir, seed=0, **RUN)
    first.train(8, progress=False)
    written = snapshot(logdir)
    with pytest.raises(RunLockedError, match=r"in use by a fine-tuning run of DRP/Reach-v0 in "
                       r"this process .*take_over=True"):
        Finetuner.from_env("DRP/Reach-v0", logdir=logdir, seed=0, **RUN)  # a re-run cell
    with pytest.raises(RunLockedError, match="in this process"):
        Finetuner.load(logdir)
    assert snapshot(logdir) == written  # the first run's metrics and checkpoint untouched
    first.train(10, progress=False)  # and it goes on
    first.close()
    again = Finetuner.from_env("DRP/Reach-v0", logdir=logdir)  # closed: resumable
    assert again.env_steps == 10
    again.close()


def test_take_over_moves_the_folder_and_the_old_run_stops_writing(tmp_path):
    from agents.run.finetuner import Finetuner
    from drp_models.runtime.run_lock import RunLockedError

    logdir = tmp_path / "run"
    old = Finetuner.from_env("DRP/Reach-v0", logdir=logdir, seed=0, **RUN)
    old.train(8, progress=False)
    new = Finetuner.from_env("DRP/Reach-v0", logdir=logdir, take_over=True)
    assert new.env_steps == 8  # it resumed the old run's checkpoint
    for write in (lambda: old.train(12, progress=False), old.save):
        with pytest.raises(RunLockedError, match="taken over by another run of this process"):
            write()
    old.close()  # gives back nothing: the folder is the new run's
    new.train(12, progress=False)
    assert new.save().name == "step-000000012.pt"
    new.close()


def test_a_finetuner_left_to_the_garbage_collector_gives_its_folder_back(tmp_path):
    from agents.run.finetuner import Finetuner

    logdir = tmp_path / "run"
    Finetuner.from_env("DRP/Reach-v0", logdir=logdir, seed=0, **RUN).train(8, progress=False)
    again = Finetuner.from_env("DRP/Reach-v0", logdir=logdir)  # nothing refers to the first
    assert again.env_steps == 8
    again.close()


def test_pretraining_on_a_folder_held_in_this_process_is_refused_or_takes_it(ws, tmp_path):
    from drp_models.pretrain import pretrain
    from drp_models.pretrain_cli import config_from_args
    from drp_models.runtime.run_lock import RunLock, RunLockedError

    args = build_parser().parse_args(_fill(PT, ws))
    cfg = config_from_args(args)
    logdir = tmp_path / "pt"
    holder = RunLock(logdir, owner="a notebook's run")
    with pytest.raises(RunLockedError, match="in use by a notebook's run in this process"):
        pretrain(cfg, logdir)
    pretrain(cfg, logdir, take_over=True)
    assert holder.taken_over and (logdir / "pretrained").is_dir()
    holder.release()


def test_pretrain_says_when_it_resumes(ws, tmp_path, capsys):
    argv = _fill([*PT[:3], "--logdir", str(tmp_path / "pt"), *PT[5:]], ws)
    assert main(argv) == 0
    assert "resuming" not in capsys.readouterr().out
    steps = argv.index("--steps") + 1
    argv[steps] = "2"
    assert main(argv) == 0
    out = capsys.readouterr().out
    checkpoint = tmp_path / "pt" / "checkpoints" / "step-000000001.pt"
    assert f"resuming {tmp_path / 'pt'} at step 1 (checkpoint {checkpoint})" in out
    assert "applied on resume: steps 1 -> 2" in out


@pytest.mark.parametrize("kwargs, needle", [
    ({"batch_size": 2.7}, "FinetuneConfig.batch_size must be an int, got float 2.7"),
    ({"seq_len": 4.5}, "FinetuneConfig.seq_len must be an int, got float 4.5"),
    ({"grad_clip": -1}, "FinetuneConfig.grad_clip must be > 0"),
    ({"seed": 2.7}, "seed must be an int >= 0, got 2.7"),
    ({"num_envs": 0}, "num_envs must be an int >= 1, got 0"),
])
def test_finetuner_from_env_refuses_bad_values_before_making_anything(tmp_path, kwargs, needle):
    from agents.run.finetuner import Finetuner

    with pytest.raises(ValueError, match=needle):
        Finetuner.from_env("DRP/Reach-v0", variant="scratch", preset="tiny",
                           logdir=tmp_path / "run", **kwargs)
    assert not (tmp_path / "run").exists()


def test_an_evaluation_video_path_is_checked_before_the_first_episode(ws):
    import gymnasium as gym

    from agents.run.evaluation import run_episodes

    env = gym.make("DRP/Reach-v0")
    calls = []

    def policy(obs):
        calls.append(1)
        return env.action_space.sample()

    try:
        for path, needle in ((ws / "afolder", "is a folder"), (ws / "afile" / "e.mp4", "lies "
                             "under"), (ws / "clip.gif", "no video suffix")):
            with pytest.raises(ValueError, match=needle):
                run_episodes(env, policy, episodes=1, video_path=path)
    finally:
        env.close()
    assert calls == []  # no episode ran


def test_a_run_refused_after_its_folder_was_made_leaves_no_folder(tmp_path):
    from agents.run.finetuner import Finetuner

    with pytest.raises(ValueError, match="CartPole-v1"):  # no pixels: found once the env is made
        Finetuner.from_env("CartPole-v1", variant="scratch", preset="tiny",
                           logdir=tmp_path / "new" / "run")
    assert not (tmp_path / "new").exists()
