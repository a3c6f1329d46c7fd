"""The simulator pre-training corpus (`drp videos`) renders readable, labelled videos of every
non-target body, under both kinds of behaviour, and resumes a killed run to the same corpus."""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from dm_control import suite

from drp_envs.metaworld import metaworld_task_names
from drp_envs.sim_corpus import (
    DEFAULT_SOURCES,
    EVALUATION_TARGETS,
    LEFT_OUT_DOMAINS,
    MIN_FOREGROUND_PIXELS,
    POLICIES,
    HeldRandom,
    OrnsteinUhlenbeck,
    Recorder,
    Source,
    policy_of,
    source_by_name,
    with_metaworld_stride,
)
from drp_models.data.corpora import discover
from drp_models.data.sim_videos import (
    DEFAULT_FRAMES,
    DEFAULT_VIDEOS_PER_SOURCE,
    add_command,
    render_corpus,
)
from drp_models.data.video_io import read_video

TINY = (source_by_name("dmc-finger-spin"), source_by_name("mw-window-open"))
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    paths = render_corpus(
        out, videos_per_source=3, frames=12, seed=0, image_size=32, sources=TINY, progress=False
    )
    return out, paths


def _moves(frames: np.ndarray) -> float:
    return float(np.abs(np.diff(frames.astype(np.int16), axis=0)).mean())


def test_tiny_corpus_videos_read_back(tiny_corpus):
    out, paths = tiny_corpus
    assert [p.name for p in paths] == [f"{s.name}-{n}.mp4" for s in TINY for n in range(3)]
    for path in paths:
        frames = read_video(path, image_size=32)
        assert frames.shape == (12, 32, 32, 3) and frames.dtype == np.uint8
        assert frames.std() > 5  # a rendered scene, not a blank
        assert _moves(frames) > 0.05  # it moves, under every policy
    labels = json.loads((out / "labels.json").read_text())
    assert labels["dmc-finger-spin-1"] == {"source": "dmc-finger-spin", "policy": "held",
                                           "frames": 12}
    assert [labels[f"mw-window-open-{n}"]["policy"] for n in range(3)] == list(
        POLICIES["metaworld"])
    settings = json.loads((out / "corpus.json").read_text())
    assert settings["videos"] == 6 and settings["total_frames"] == 72 and settings["complete"]
    assert settings["counts"]["mw-window-open"] == {
        kind: {"videos": 1, "frames": 12} for kind in ("held", "ou", "scripted")}
    assert settings["counts"]["dmc-finger-spin"]["ou"] == {"videos": 2, "frames": 24}
    assert settings["policies"]["scripted"] == {"videos": 1, "frames": 12}
    assert settings["disk_bytes"] == sum(p.stat().st_size for p in paths)
    assert (out / "split.json").is_file()
    assert not list(out.glob(".*"))  # no temporary files left


def test_corpus_folder_is_a_labelled_files_corpus(tiny_corpus):
    out, _ = tiny_corpus
    records = discover(out)
    assert [(r.id, r.label) for r in records] == [
        (f"{s.name}-{n}", s.name) for s in TINY for n in range(3)
    ]


def test_rendering_is_deterministic(tiny_corpus, tmp_path):
    out, paths = tiny_corpus
    again = render_corpus(tmp_path, videos_per_source=1, frames=12, seed=0, image_size=32,
                          sources=TINY[:1], progress=False)
    np.testing.assert_array_equal(read_video(again[0], 32), read_video(paths[0], 32))


def test_default_sources_are_every_body_but_the_evaluation_targets():
    names = [s.name for s in DEFAULT_SOURCES]
    assert len(set(names)) == len(names)
    for source in DEFAULT_SOURCES:
        assert source.domain not in EVALUATION_TARGETS and source.task not in EVALUATION_TARGETS
    dmc = {(s.domain, s.task) for s in DEFAULT_SOURCES if s.simulator == "dmc"}
    expected = {(d, t) for d, t in suite.ALL_TASKS
                if d not in EVALUATION_TARGETS and d not in LEFT_OUT_DOMAINS}
    assert dmc == expected
    assert {"walker", "hopper", "cheetah"} <= set(EVALUATION_TARGETS)
    metaworld = {s.task for s in DEFAULT_SOURCES if s.simulator == "metaworld"}
    assert metaworld == set(metaworld_task_names()) - set(EVALUATION_TARGETS)
    assert len(metaworld) == 44 and "pick-place-v3" in metaworld and "push-v3" in metaworld
    assert all(s.frame_stride == 3 for s in DEFAULT_SOURCES if s.simulator == "metaworld")
    with pytest.raises(ValueError, match="evaluation target"):
        render_corpus("unused", sources=[Source("walk", "dmc", "run", "walker")])
    with pytest.raises(ValueError, match="evaluation target"):
        render_corpus("unused", sources=[Source("mw-reach", "metaworld", "reach-v3")])
    with pytest.raises(ValueError, match="unknown source"):
        source_by_name("dmc-walker-run")
    with pytest.raises(ValueError, match="frames"):
        render_corpus("unused", frames=1, sources=TINY)


def test_the_default_corpus_holds_200k_frames_with_every_policy_in_equal_shares():
    assert len(DEFAULT_SOURCES) * DEFAULT_VIDEOS_PER_SOURCE * DEFAULT_FRAMES >= 200_000
    for source in DEFAULT_SOURCES:
        kinds = [policy_of(source, n) for n in range(DEFAULT_VIDEOS_PER_SOURCE)]
        assert {kinds.count(k) for k in source.policies} == {
            DEFAULT_VIDEOS_PER_SOURCE // len(source.policies)}
        assert "ou" in kinds and "held" in kinds  # correlated random actions everywhere
        assert ("scripted" in kinds) == (source.simulator == "metaworld")


def test_bodies_group_the_sources_that_show_one_body():
    dog = [s for s in DEFAULT_SOURCES if s.domain == "dog"]
    assert len(dog) == 5 and {s.body for s in dog} == {"dmc-dog"}
    assert source_by_name("dmc-humanoid-cmu-run").body == "dmc-humanoid"
    assert source_by_name("dmc-stacker-stack-4").body == "dmc-manipulator"
    doors = {s.name for s in DEFAULT_SOURCES if s.body == "mw-door"}
    assert doors == {"mw-door-close", "mw-door-open", "mw-door-unlock"}
    assert source_by_name("mw-disassemble").body == source_by_name("mw-assembly").body
    assert source_by_name("mw-push-wall").body == "mw-push"


@pytest.mark.slow
@pytest.mark.parametrize("source", DEFAULT_SOURCES, ids=lambda s: s.name)
def test_every_default_source_shows_its_body(source):
    """The first frame of nearly every episode shows the agent (the corpus redraws the others):
    with camera jitter, 2 of these 8 first frames of the manipulator and the stacker show no
    arm at all, which is why they keep their camera."""
    recorder = Recorder(source, 64)
    try:
        shown = [np.count_nonzero(recorder.backend.reset(seed)[1]) >= MIN_FOREGROUND_PIXELS
                 for seed in range(8)]
    finally:
        recorder.close()
    assert sum(shown) >= 7


def test_metaworld_stride_is_an_option(tmp_path):
    strided = with_metaworld_stride(TINY, 2)
    assert [s.frame_stride for s in strided] == [1, 2]
    with pytest.raises(ValueError, match="stride"):
        with_metaworld_stride(TINY, 0)
    parser = argparse.ArgumentParser(prog="drp")
    add_command(parser.add_subparsers(dest="command", required=True))
    defaults = parser.parse_args(["videos", "--out", "x"])
    assert (defaults.metaworld_stride, defaults.per_source, defaults.frames) == (
        3, DEFAULT_VIDEOS_PER_SOURCE, DEFAULT_FRAMES)
    args = parser.parse_args(["videos", "--out", str(tmp_path), "--per-source", "1",
                              "--frames", "5", "--image-size", "16", "--metaworld-stride", "5",
                              "--sources", "mw-window-open", "--quiet"])
    assert args.func(args) == 0
    stored = json.loads((tmp_path / "corpus.json").read_text())
    assert [s["frame_stride"] for s in stored["sources"]] == [5]
    one = Recorder(TINY[1], 16)
    try:
        assert one.fps * 3 == pytest.approx(80.0)  # Meta-World's 80 Hz at the default stride
    finally:
        one.close()


def test_exploration_actions_are_temporally_correlated():
    rng = np.random.default_rng(0)
    ou = OrnsteinUhlenbeck(2, theta=0.1, sigma=0.3, rng=rng)
    ou_path = np.stack([ou() for _ in range(2000)])
    lag1 = np.corrcoef(ou_path[:-1, 0], ou_path[1:, 0])[0, 1]
    assert lag1 > 0.8  # white noise would be ~0
    held = HeldRandom(-np.ones(3), np.ones(3), hold=4, rng=rng)
    held_path = np.stack([held() for _ in range(12)])
    for start in (0, 4, 8):
        assert (held_path[start : start + 4] == held_path[start]).all()
    assert not np.array_equal(held_path[0], held_path[4])
    assert (np.abs(held_path) <= 1).all()


def test_videos_command_line(tmp_path):
    parser = argparse.ArgumentParser(prog="drp")
    add_command(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(
        ["videos", "--out", str(tmp_path), "--per-source", "2", "--frames", "6", "--seed", "3"]
        + ["--image-size", "32", "--sources", "dmc-reacher-easy", "--quiet"]
    )
    assert args.func(args) == 0
    assert sorted(p.name for p in tmp_path.glob("*.mp4")) == [
        "dmc-reacher-easy-0.mp4",
        "dmc-reacher-easy-1.mp4",
    ]
    assert read_video(tmp_path / "dmc-reacher-easy-1.mp4").shape[0] == 6


def _corpus(folder: Path) -> dict[str, bytes | dict]:
    """Every file of a corpus folder; corpus.json without the timing of its last run."""
    files: dict[str, bytes | dict] = {p.name: p.read_bytes() for p in sorted(folder.iterdir())}
    record = json.loads(files.pop("corpus.json"))
    record.pop("last_run")
    files["corpus.json"] = record
    return files


RESUME = {"videos_per_source": 4, "frames": 8, "image_size": 32, "seed": 1, "sources": TINY,
          "progress": False}


@pytest.fixture(scope="module")
def reference_corpus(tmp_path_factory):
    """The corpus of one uninterrupted run, rendered by two worker processes."""
    out = tmp_path_factory.mktemp("reference")
    render_corpus(out, workers=2, **RESUME)
    return _corpus(out)


def test_a_killed_run_resumes_to_the_same_corpus(reference_corpus, tmp_path):
    argv = ["videos", "--out", str(tmp_path), "--per-source", "4", "--frames", "8",
            "--image-size", "32", "--seed", "1", "--sources", ",".join(s.name for s in TINY)]
    code = "import sys; from agents.apps.cli import main; sys.exit(main(sys.argv[1:]))"
    run = subprocess.Popen([sys.executable, "-c", code, *argv], cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "corpus.json").is_file() and time.monotonic() < deadline:
            assert run.poll() is None, "drp videos ended before its first checkpoint"
            time.sleep(0.05)
        os.kill(run.pid, signal.SIGKILL)  # right after the first checkpoint
    finally:
        run.kill()
        run.wait()
    record = json.loads((tmp_path / "corpus.json").read_text())
    assert not record["complete"] and record["videos"] < 8
    render_corpus(tmp_path, **RESUME)
    resumed = json.loads((tmp_path / "corpus.json").read_text())
    assert resumed["last_run"]["kept"] >= 1 and resumed["complete"]
    assert _corpus(tmp_path) == reference_corpus


def test_videos_finished_after_the_last_checkpoint_are_kept(reference_corpus, tmp_path):
    """A kill between checkpoints leaves finished videos that labels.json does not list yet: the
    rerun keeps them (their frames counted from the file) and renders only the rest."""
    render_corpus(tmp_path, **{**RESUME, "videos_per_source": 2})
    labels = json.loads((tmp_path / "labels.json").read_text())
    del labels["mw-window-open-1"]
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    (tmp_path / "split.json").unlink()
    before = (tmp_path / "mw-window-open-1.mp4").stat().st_mtime_ns
    render_corpus(tmp_path, **RESUME)
    assert (tmp_path / "mw-window-open-1.mp4").stat().st_mtime_ns == before
    last = json.loads((tmp_path / "corpus.json").read_text())["last_run"]
    assert (last["kept"], last["rendered"]) == (4, 4)
    assert _corpus(tmp_path) == reference_corpus


def test_a_rerun_with_other_settings_is_refused(tiny_corpus):
    out, _ = tiny_corpus
    with pytest.raises(ValueError, match="other settings.*seed"):
        render_corpus(out, videos_per_source=3, frames=12, seed=1, image_size=32, sources=TINY,
                      progress=False)
    with pytest.raises(ValueError, match="mw-window-open rendered otherwise"):
        render_corpus(out, videos_per_source=3, frames=12, seed=0, image_size=32,
                      sources=with_metaworld_stride(TINY, 2), progress=False)
