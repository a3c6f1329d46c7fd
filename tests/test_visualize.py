"""drp visualize: each of the paper's analysis figures is written from a checkpoint and clips."""

import json

import numpy as np
import pytest
import torch

from drp_models.config import get_preset
from drp_models.extract import extract_corpus
from drp_models.model import DRPModel
from drp_models.pretrained import save_pretrained
from drp_models.video_io import write_video
from drp_models.visualize import add_command, visualize


def _moving_square(direction: int, seed: int, frames: int = 14) -> np.ndarray:
    rng = np.random.default_rng(seed)
    video = np.zeros((frames, 64, 64, 3), np.uint8)
    video[:] = rng.integers(40, 80, size=3, dtype=np.uint8)
    x0, y0 = int(rng.integers(10, 30)), int(rng.integers(10, 40))
    for t in range(frames):
        x = x0 + direction * 2 * t
        video[t, y0 : y0 + 14, x : x + 14] = (230, 200, 40)
        video[t, y0 + 3 : y0 + 6, x + 3 : x + 6] = (20, 20, 200)  # texture to track
    return video


@pytest.fixture(scope="module")
def corpus_and_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("vis")
    videos = root / "videos"
    labels = {}
    for i in range(6):
        direction = 1 if i % 2 == 0 else -1
        name = f"clip{i}"
        write_video(videos / f"{name}.mp4", _moving_square(direction, seed=i), fps=10)
        labels[name] = "right" if direction > 0 else "left"
    (videos / "labels.json").write_text(json.dumps(labels))
    cache = root / "cache"
    extract_corpus(videos, cache, min_frames=10, progress=False)
    torch.manual_seed(0)
    model = DRPModel(get_preset("small"))
    ckpt = save_pretrained(model, root / "pretrained")
    return cache, ckpt


def test_visualize_writes_all_three_figures(corpus_and_model, tmp_path):
    cache, ckpt = corpus_and_model
    paths = visualize(ckpt, cache, tmp_path, num_clips=2, context_steps=3, clips_per_label=4,
                      seq_len=10, device="cpu")
    assert set(paths) == {"open_loop", "reconstruction", "tsne"}
    for path in paths.values():
        assert path.is_file() and path.stat().st_size > 5000
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unknown_label_is_a_clear_error(corpus_and_model, tmp_path):
    cache, ckpt = corpus_and_model
    from drp_models.dataset import ClipSampler
    from drp_models.pretrained import load_pretrained
    from drp_models.visualize import clip_motion_features

    model = load_pretrained(ckpt, device="cpu")
    sampler = ClipSampler(cache, seq_len=10)
    with pytest.raises(ValueError, match="not in the corpus"):
        clip_motion_features(model, sampler, labels=["up"], clips_per_label=2)


def test_cli_parses_visualize():
    import argparse

    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers(dest="cmd"))
    args = parser.parse_args(["visualize", "--checkpoint", "c", "--data", "d", "--out", "o"])
    assert args.func is not None and args.clips == 4
