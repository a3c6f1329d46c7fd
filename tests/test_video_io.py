"""Video readers and corpus layouts, on real files written by the tests."""

import json

import cv2
import numpy as np
import pytest

from drp_models.data.corpora import VideoRecord, detect_layout, discover, load_frames
from drp_models.data.video_io import VideoReadError, read_frames_dir, read_video, write_video


def moving_square(num_frames: int, height: int = 64, width: int = 64, seed: int = 0) -> np.ndarray:
    """A coloured square sliding over a flat background: smooth content that codecs keep well."""
    rng = np.random.default_rng(seed)
    colour = rng.integers(120, 255, size=3)
    frames = np.full((num_frames, height, width, 3), 30, np.uint8)
    for t in range(num_frames):
        x = 4 + (2 * t) % (width - 20)
        frames[t, height // 3 : height // 3 + 16, x : x + 16] = colour
    return frames


@pytest.mark.parametrize("suffix", [".mp4", ".webm", ".avi", ".mkv"])
def test_write_then_read_round_trip(tmp_path, suffix):
    frames = moving_square(12)
    path = write_video(tmp_path / f"clip{suffix}", frames)
    back = read_video(path, image_size=64)
    assert back.dtype == np.uint8 and back.shape == frames.shape
    assert np.abs(back.astype(int) - frames.astype(int)).mean() < 6.0


def test_read_squashes_to_image_size_and_keeps_rgb_order(tmp_path):
    frames = np.zeros((5, 48, 80, 3), np.uint8)
    frames[..., 0] = 220  # pure red, non-square
    path = write_video(tmp_path / "red.avi", frames)
    back = read_video(path, image_size=32)
    assert back.shape == (5, 32, 32, 3)
    assert back[..., 0].mean() > 180 and back[..., 2].mean() < 40
    assert read_video(path, image_size=32, max_frames=3).shape[0] == 3


def test_unreadable_files_raise_video_read_error(tmp_path):
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4000))
    empty = tmp_path / "empty.webm"
    empty.write_bytes(b"")
    for path in (corrupt, empty, tmp_path / "missing.mp4"):
        with pytest.raises(VideoReadError):
            read_video(path)
    assert issubclass(VideoReadError, ValueError)


def test_write_video_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        write_video(tmp_path / "a.mp4", np.zeros((3, 8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="T, H, W, 3"):
        write_video(tmp_path / "a.mp4", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="codec"):
        write_video(tmp_path / "a.gif", np.zeros((3, 8, 8, 3), np.uint8))


def write_frames_dir(directory, frames):
    directory.mkdir(parents=True)
    for t, frame in enumerate(frames):
        cv2.imwrite(str(directory / f"{t + 1:06d}.jpg"), frame[..., ::-1])


def test_read_frames_dir(tmp_path):
    frames = moving_square(7, 96, 96)
    write_frames_dir(tmp_path / "42", frames)
    back = read_frames_dir(tmp_path / "42", image_size=64)
    assert back.shape == (7, 64, 64, 3) and back.dtype == np.uint8
    expected = np.stack([cv2.resize(f, (64, 64), interpolation=cv2.INTER_AREA) for f in frames])
    assert np.abs(back.astype(int) - expected.astype(int)).mean() < 4.0
    assert read_frames_dir(tmp_path / "42", num_frames=3).shape[0] == 3
    (tmp_path / "void").mkdir()
    with pytest.raises(VideoReadError):
        read_frames_dir(tmp_path / "void")
    with pytest.raises(VideoReadError):
        read_frames_dir(tmp_path / "absent")


def test_discover_folder_of_video_files(tmp_path):
    write_video(tmp_path / "a.mp4", moving_square(6))
    write_video(tmp_path / "sub" / "b.webm", moving_square(7, seed=1))
    write_video(tmp_path / "sub" / "deeper" / "c.avi", moving_square(8, seed=2))
    (tmp_path / "notes.txt").write_text("not a video\n")
    (tmp_path / "labels.json").write_text(json.dumps({"a": "cartpole", "sub/b": "fish"}))
    records = discover(tmp_path)
    assert detect_layout(tmp_path) == "files"
    assert [r.id for r in records] == ["a", "sub/b", "sub/deeper/c"]
    assert [r.label for r in records] == ["cartpole", "fish", None]
    assert [len(load_frames(r, 32)) for r in records] == [6, 7, 8]
    assert discover(tmp_path / "a.mp4")[0].id == "a"


def test_discover_ssv2_layout(tmp_path):
    videos = tmp_path / "20bn-something-something-v2"
    for i, video_id in enumerate(("101", "202", "303")):
        write_video(videos / f"{video_id}.webm", moving_square(5 + i, seed=i))
    labels = tmp_path / "labels"
    labels.mkdir()
    train = [
        {
            "id": "101",
            "label": "putting a cup on a table",
            "template": "Putting [something] on [something]",
            "placeholders": ["a cup", "a table"],
        },
        {"id": "202", "label": "pushing pen from left to right"},
    ]
    (labels / "something-something-v2-train.json").write_text(json.dumps(train))
    (labels / "something-something-v2-test.json").write_text(json.dumps([{"id": "303"}]))
    (labels / "labels.json").write_text(json.dumps({"Putting something on something": "0"}))
    for root in (tmp_path, videos):  # the dataset root, or the video folder with labels/ beside
        assert detect_layout(root) == "ssv2"
        records = discover(root)
        assert [r.id for r in records] == ["101", "202", "303"]
        assert [r.label for r in records] == [
            "Putting something on something",
            "pushing pen from left to right",
            None,
        ]
    assert load_frames(records[1], 64).shape == (6, 64, 64, 3)


def test_discover_frames_layout_with_list_file(tmp_path):
    root = tmp_path / "frames"
    write_frames_dir(root / "11", moving_square(4))
    write_frames_dir(root / "12", moving_square(6, seed=1))
    (tmp_path / "train_videofolder.txt").write_text("11 4 87\n12 6 3\n")
    assert detect_layout(root) == "frames"
    records = discover(root)
    assert records == [
        VideoRecord("11", root / "11", "87", 4),
        VideoRecord("12", root / "12", "3", 6),
    ]
    assert load_frames(records[1], 64).shape == (6, 64, 64, 3)


def test_forced_layout_and_errors(tmp_path):
    write_video(tmp_path / "x.webm", moving_square(4))
    (tmp_path / "something-something-v2-train.json").write_text(json.dumps([{"id": "x"}]))
    assert discover(tmp_path)[0].label is None  # ssv2, id listed without a label
    assert discover(tmp_path, layout="files")[0].id == "x"
    with pytest.raises(ValueError, match="layout"):
        discover(tmp_path, layout="youtube")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no videos found"):
        discover(tmp_path / "empty")
    with pytest.raises(ValueError, match="not found"):
        discover(tmp_path / "nowhere")
