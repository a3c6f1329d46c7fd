"""drp visualize: each of the paper's analysis figures is written from a checkpoint and clips."""

import json

import cv2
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


@pytest.fixture(scope="module")
def other_model(tmp_path_factory):
    """The same architecture with other random weights."""
    torch.manual_seed(1)
    return save_pretrained(DRPModel(get_preset("small")), tmp_path_factory.mktemp("other") / "w")


FIGURE_ARGS = dict(num_clips=2, context_steps=3, clips_per_label=4, seq_len=10, device="cpu")
# Pixel sizes (height, width) at 120 dpi: Figs. 15 and 16 are T = 10 frames of 0.9 in by
# 2 clips x 2 rows of 1 in + 0.6 in of title; the t-SNE of 2 labels is 5 x 4.5 in.
SIZES = {"open_loop": (552, 1080), "reconstruction": (552, 1080), "tsne": (540, 600)}


def _figures(checkpoint, cache, out, seed=0) -> dict[str, np.ndarray]:
    paths = visualize(checkpoint, cache, out, seed=seed, **FIGURE_ARGS)
    assert paths == {name: out / f"{name}.png" for name in SIZES}
    return {name: cv2.imread(str(path)) for name, path in paths.items()}


@pytest.fixture(scope="module")
def figures(corpus_and_model, tmp_path_factory):
    cache, ckpt = corpus_and_model
    return _figures(ckpt, cache, tmp_path_factory.mktemp("figures"))


def _bands(changed_rows: np.ndarray) -> list[tuple[int, int]]:
    """The runs of consecutive True rows, as (first, last)."""
    runs: list[list[int]] = []
    for y in np.flatnonzero(changed_rows):
        if runs and y == runs[-1][1] + 1:
            runs[-1][1] = y
        else:
            runs.append([y, y])
    return [(a, b) for a, b in runs]


def _changed_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a != b).any(axis=(1, 2))


def test_visualize_writes_all_three_figures_at_their_size(figures):
    for name, image in figures.items():
        assert image is not None, name
        shape = image.shape
        assert shape == (*SIZES[name], 3), name
        assert image.std() > 10  # drawn, not a blank page


def test_same_inputs_same_figures(corpus_and_model, figures, tmp_path):
    cache, ckpt = corpus_and_model
    again = _figures(ckpt, cache, tmp_path)
    for name in SIZES:
        np.testing.assert_array_equal(again[name], figures[name], err_msg=name)


def test_figures_follow_their_inputs(corpus_and_model, other_model, figures, tmp_path):
    cache, ckpt = corpus_and_model
    other_clips = _figures(ckpt, cache, tmp_path / "clips", seed=1)
    other_weights = _figures(other_model, cache, tmp_path / "weights")
    for name in SIZES:
        clips_differ = bool((other_clips[name] != figures[name]).any())
        weights_differ = bool((other_weights[name] != figures[name]).any())
        assert clips_differ, f"{name} ignores the clips"
        assert weights_differ, f"{name} ignores the model"
    for name in ("open_loop", "reconstruction"):
        # other clips change all four image rows (GT 0, model 0, GT 1, model 1) ...
        rows = _bands(_changed_rows(other_clips[name], figures[name]))
        assert len(rows) == 4, rows
        # ... other weights only the model's rows: the ground truth stays as it was
        changed = _changed_rows(other_weights[name], figures[name])
        for (first, last), is_model_row in zip(rows, (False, True, False, True), strict=True):
            row_changed = bool(changed[first : last + 1].any())
            assert row_changed == is_model_row, f"{name}: image row at y={first}..{last}"
        inside = np.zeros_like(changed)
        for first, last in rows:
            inside[first : last + 1] = True
        assert not (changed & ~inside).any(), name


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
    from agents.apps.cli import main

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
