"""drp visualize: each of the paper's analysis figures is written from a checkpoint and clips."""

import json

import numpy as np
import pytest
import torch

from drp_models.config import get_preset
from drp_models.data.extract import extract_corpus
from drp_models.data.video_io import write_video
from drp_models.model import DRPModel
from drp_models.pretrained import save_pretrained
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
    from drp_models.data.sampler import ClipSampler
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


def test_raw_videos_are_extracted_into_the_output_folder_not_the_data(tmp_path):
    videos = tmp_path / "videos"
    for i, direction in enumerate((1, -1, 1, -1)):
        write_video(videos / f"clip{i}.mp4", _moving_square(direction, seed=i), fps=10)
    torch.manual_seed(0)
    ckpt = save_pretrained(DRPModel(get_preset("small")), tmp_path / "pretrained")
    with pytest.warns(UserWarning, match="no t-SNE figure"):
        paths = visualize(ckpt, videos, tmp_path / "out", num_clips=1, context_steps=3,
                          clips_per_label=1, seq_len=10, device="cpu")
    assert sorted(p.name for p in videos.iterdir()) == [f"clip{i}.mp4" for i in range(4)]
    assert (tmp_path / "out" / "atomic-cache" / "meta.json").is_file()
    assert paths["open_loop"].is_file()


def _bad_input(argv, capsys) -> str:
    from agents.cli import main

    assert main(["visualize", *argv]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("change, needle", [
    ({"--checkpoint": "/no/such/weights"}, "unknown pre-trained model '/no/such/weights'"),
    ({"--data": "/no/such/data"}, "--data /no/such/data does not exist"),
    ({"--clips": "0"}, "--clips must be >= 1"),
    ({"--context": "10"}, "--context must be in [1, --seq-len=10)"),
    ({"--seq-len": "1"}, "--seq-len must be >= 2"),
    ({"--labels": "up"}, "not in the corpus"),
    ({"--device": "bogus"}, "unknown device 'bogus'"),
])
def test_bad_input_is_one_line(corpus_and_model, tmp_path, capsys, change, needle):
    cache, ckpt = corpus_and_model
    args = {"--checkpoint": str(ckpt), "--data": str(cache), "--out": str(tmp_path / "o"),
            "--seq-len": "10", "--context": "3", "--clips-per-label": "2", "--device": "cpu"}
    args.update(change)
    assert needle in _bad_input([x for kv in args.items() for x in kv], capsys)


def test_out_that_is_a_file_is_one_line(corpus_and_model, tmp_path, capsys):
    cache, ckpt = corpus_and_model
    (tmp_path / "file").write_text("x")
    line = _bad_input(["--checkpoint", str(ckpt), "--data", str(cache), "--out",
                       str(tmp_path / "file")], capsys)
    assert "is a file" in line
