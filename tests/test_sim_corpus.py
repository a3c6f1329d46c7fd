"""The simulator pre-training corpus (`drp videos`) renders readable, labelled videos."""

import argparse
import json

import numpy as np
import pytest

from drp_envs.sim_corpus import (
    DEFAULT_SOURCES,
    EVALUATION_TARGETS,
    HeldRandom,
    OrnsteinUhlenbeck,
    Source,
    source_by_name,
)
from drp_models.data.corpora import discover
from drp_models.data.sim_videos import add_command, render_corpus
from drp_models.data.video_io import read_video

TINY = (source_by_name("dmc-finger-spin"), source_by_name("mw-window-open"))


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    paths = render_corpus(
        out, videos_per_source=1, frames=12, seed=0, image_size=32, sources=TINY, progress=False
    )
    return out, paths


def test_tiny_corpus_videos_read_back(tiny_corpus):
    out, paths = tiny_corpus
    assert [p.name for p in paths] == ["dmc-finger-spin-0.mp4", "mw-window-open-0.mp4"]
    for path in paths:
        frames = read_video(path, image_size=32)
        assert frames.shape == (12, 32, 32, 3) and frames.dtype == np.uint8
        assert frames.std() > 5  # a rendered scene, not a blank
        assert np.abs(np.diff(frames.astype(np.int16), axis=0)).mean() > 0.05  # it moves
    labels = json.loads((out / "labels.json").read_text())
    assert labels == {"dmc-finger-spin-0": "dmc-finger-spin", "mw-window-open-0": "mw-window-open"}
    settings = json.loads((out / "corpus.json").read_text())
    assert settings["videos"] == 2 and settings["total_frames"] == 24
    assert not list(out.glob(".*"))  # no temporary files left


def test_corpus_folder_is_a_labelled_files_corpus(tiny_corpus):
    out, _ = tiny_corpus
    records = discover(out)
    assert [(r.id, r.label) for r in records] == [
        ("dmc-finger-spin-0", "dmc-finger-spin"),
        ("mw-window-open-0", "mw-window-open"),
    ]


def test_rendering_is_deterministic(tiny_corpus, tmp_path):
    out, paths = tiny_corpus
    again = render_corpus(
        tmp_path,
        videos_per_source=1,
        frames=12,
        seed=0,
        image_size=32,
        sources=TINY[:1],
        progress=False,
    )
    np.testing.assert_array_equal(read_video(again[0], 32), read_video(paths[0], 32))


def test_default_sources_exclude_the_evaluation_targets():
    names = [s.name for s in DEFAULT_SOURCES]
    assert len(set(names)) == len(names) >= 16
    for source in DEFAULT_SOURCES:
        assert source.domain not in EVALUATION_TARGETS and source.task not in EVALUATION_TARGETS
    with pytest.raises(ValueError, match="evaluation target"):
        render_corpus("unused", sources=[Source("walk", "dmc", "run", "walker")])
    with pytest.raises(ValueError, match="evaluation target"):
        render_corpus("unused", sources=[Source("mw-reach", "metaworld", "reach-v3")])
    with pytest.raises(ValueError, match="unknown source"):
        source_by_name("dmc-walker-run")
    with pytest.raises(ValueError, match="frames"):
        render_corpus("unused", frames=1, sources=TINY)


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
