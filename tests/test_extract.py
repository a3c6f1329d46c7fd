"""The atomic-action cache: shards, reports, resumability, determinism and `drp extract`."""

import argparse
import json

import numpy as np
import pytest

from drp_envs.atomic import AtomicConfig, extract_clip
from drp_models.data.corpora import discover
from drp_models.data.extract import add_command, extract_corpus, split_records, video_seed
from drp_models.data.shards import META_FILE, shard_name
from drp_models.data.video_io import read_video, write_video
from drp_models.runtime.atomic_write import temp_path

CONFIG = AtomicConfig(num_points=4, patch_size=8, image_size=32)
GOOD = ("clip-a", "clip-b", "clip-c", "clip-d", "clip-e")


def moving_square(num_frames: int, size: int = 64, seed: int = 0) -> np.ndarray:
    """A textured square drifting over a flat background."""
    rng = np.random.default_rng(seed)
    patch = rng.integers(80, 255, size=(16, 16, 3)).astype(np.uint8)
    frames = np.full((num_frames, size, size, 3), 30, np.uint8)
    for t in range(num_frames):
        x, y = 4 + (t * (1 + seed % 3)) % (size - 24), 10 + t % 7
        frames[t, y : y + 16, x : x + 16] = patch
    return frames


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """Five good videos of 26-34 frames, one corrupt file, one 8-frame video, plus labels."""
    root = tmp_path_factory.mktemp("corpus")
    for i, video_id in enumerate(GOOD):
        write_video(root / f"{video_id}.mp4", moving_square(26 + 2 * i, seed=i))
    (root / "broken.mp4").write_bytes(np.random.default_rng(1).bytes(5000))
    write_video(root / "tiny.avi", moving_square(8))
    (root / "labels.json").write_text(json.dumps({v: f"label-{v[-1]}" for v in GOOD}))
    return root


def test_extract_skips_corrupt_and_short_videos_and_reports_them(corpus, tmp_path):
    report = extract_corpus(corpus, tmp_path, config=CONFIG, progress=False)
    assert report.ok == list(GOOD)
    assert list(report.skipped) == ["broken"] and "broken.mp4" in report.skipped["broken"]
    assert report.too_short == {"tiny": 8}
    on_disk = json.loads(report.report_path.read_text())
    assert on_disk["ok"] == list(GOOD) and on_disk["too_short"] == {"tiny": 8}
    assert list(on_disk["skipped"]) == ["broken"]
    meta = json.loads((tmp_path / META_FILE).read_text())
    assert meta["image_size"] == 32 and meta["atomic_config"]["num_points"] == 4

    with np.load(report.shard_path) as shard:
        lengths = shard["lengths"]
        assert list(lengths) == [26, 28, 30, 32, 34]
        assert list(shard["offsets"]) == list(np.cumsum(lengths) - lengths)
        n = int(lengths.sum())
        assert report.num_frames == n
        assert shard["pixels"].shape == (n, 32, 32, 3) and shard["pixels"].dtype == np.uint8
        assert shard["atomic_flow"].shape == (n, 4, 8, 8, 2)
        assert shard["atomic_flow"].dtype == np.float16
        assert shard["atomic_coords"].shape == (n, 4, 2)
        assert shard["atomic_mask"].shape == (n, 4) and shard["atomic_mask"].dtype == np.uint8
        assert list(shard["ids"]) == list(GOOD)
        assert list(shard["labels"]) == [f"label-{v[-1]}" for v in GOOD]
        # each video's first entry has no previous frame: zero tokens, mask 0
        assert not shard["atomic_mask"][shard["offsets"]].any()
        assert shard["atomic_mask"].mean() > 0.5

        # tokens are extract_clip over the WHOLE video with the per-video seed
        frames = read_video(corpus / "clip-c.mp4", image_size=32)
        tokens = extract_clip(frames, config=CONFIG, seed=video_seed(0, "clip-c"))
        span = slice(int(shard["offsets"][2]), int(shard["offsets"][2] + lengths[2]))
        np.testing.assert_array_equal(shard["pixels"][span], frames)
        np.testing.assert_allclose(
            shard["atomic_flow"][span], tokens["atomic_flow"], atol=2e-2, rtol=1e-3
        )
        np.testing.assert_allclose(shard["atomic_coords"][span], tokens["atomic_coords"])
        np.testing.assert_array_equal(shard["atomic_mask"][span], tokens["atomic_mask"])


def test_finished_shard_is_not_rebuilt(corpus, tmp_path):
    first = extract_corpus(corpus, tmp_path, config=CONFIG, progress=False)
    stamp = first.shard_path.stat().st_mtime_ns
    second = extract_corpus(corpus, tmp_path, config=CONFIG, progress=False)
    assert first.rebuilt and not second.rebuilt
    assert first.shard_path.stat().st_mtime_ns == stamp
    assert second.ok == first.ok and second.skipped == first.skipped


def test_leftover_tmp_file_of_a_killed_run_is_ignored(corpus, tmp_path):
    name = shard_name(0, 1)
    leftover = temp_path(tmp_path / name, pid=2**22 + 12345)  # a pid above Linux's pid_max
    leftover.write_bytes(b"half a shard")
    report = extract_corpus(corpus, tmp_path, config=CONFIG, progress=False)
    assert report.rebuilt and report.ok == list(GOOD)
    assert sorted(p.name for p in tmp_path.glob("shard-*.npz")) == [name]
    assert not leftover.exists()


def test_shards_partition_the_corpus_exactly_once(corpus, tmp_path):
    records = discover(corpus)
    parts = [split_records(records, i, 3) for i in range(3)]
    assert sorted(r.id for part in parts for r in part) == sorted(r.id for r in records)
    oks = []
    for i in range(3):
        report = extract_corpus(
            corpus, tmp_path, shard=i, num_shards=3, config=CONFIG, progress=False
        )
        assert report.shard_path.name == shard_name(i, 3)
        oks.extend(report.ok)
        with np.load(report.shard_path) as shard:
            assert list(shard["ids"]) == report.ok
    assert sorted(oks) == list(GOOD)
    with pytest.raises(ValueError, match="shard"):
        extract_corpus(corpus, tmp_path, shard=3, num_shards=3, config=CONFIG, progress=False)


def test_extraction_is_deterministic_and_seeded_per_video(corpus, tmp_path):
    a = extract_corpus(corpus, tmp_path / "a", config=CONFIG, seed=3, progress=False)
    b = extract_corpus(corpus, tmp_path / "b", config=CONFIG, seed=3, progress=False)
    with np.load(a.shard_path) as x, np.load(b.shard_path) as y:
        for key in ("pixels", "atomic_flow", "atomic_coords", "atomic_mask"):
            np.testing.assert_array_equal(x[key], y[key])
    assert video_seed(3, "clip-a") == video_seed(3, "clip-a")
    assert len({video_seed(3, v) for v in GOOD} | {video_seed(4, "clip-a")}) == len(GOOD) + 1


def test_cache_built_with_other_settings_is_refused(corpus, tmp_path):
    extract_corpus(corpus, tmp_path, config=CONFIG, progress=False)
    other = AtomicConfig(num_points=8, patch_size=8, image_size=32)
    with pytest.raises(ValueError, match="other settings"):
        extract_corpus(corpus, tmp_path, config=other, progress=False)


def test_extract_command_line(corpus, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="drp")
    add_command(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "cache"
    args = parser.parse_args(
        ["extract", "--data", str(corpus), "--out", str(out), "--shard", "1", "--num-shards", "2"]
        + ["--num-points", "4", "--patch-size", "8", "--image-size", "32", "--mode", "global"]
        + ["--min-frames", "30", "--quiet"]
    )
    assert args.func(args) == 0
    report = json.loads((out / "shard-00001-of-00002-report.json").read_text())
    # sorted ids, odd positions: clip-a (26 < 30 frames), clip-c, clip-e
    assert report["ok"] == ["clip-c", "clip-e"]
    assert report["too_short"] == {"clip-a": 26}
    with np.load(out / shard_name(1, 2)) as shard:
        assert shard["atomic_flow"].shape == (30 + 34, 1, 8, 8, 2)  # global mode: one token a frame
    assert "already built" not in capsys.readouterr().out


def test_extract_command_line_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="drp")
    add_command(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "cache"
    args = parser.parse_args(["extract", "--data", str(tmp_path / "absent"), "--out", str(out)])
    assert args.func(args) == 2
    assert "not found" in capsys.readouterr().err
    assert not out.exists()


def test_a_shard_whose_videos_all_failed_is_not_kept_and_is_built_once_fixed(tmp_path, capsys):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    broken = corpus / "clip-x.mp4"
    broken.write_bytes(np.random.default_rng(2).bytes(4000))
    out = tmp_path / "cache"
    first = extract_corpus(corpus, out, config=CONFIG, progress=False)
    assert first.ok == [] and list(first.skipped) == ["clip-x"]
    assert not first.shard_path.exists()  # no empty shard that later runs take as finished
    assert json.loads(first.report_path.read_text())["written"] is False
    write_video(broken, moving_square(30))  # the video is fixed
    second = extract_corpus(corpus, out, config=CONFIG, progress=False)
    assert second.rebuilt and second.ok == ["clip-x"] and second.shard_path.exists()
    with np.load(second.shard_path) as shard:
        assert list(shard["ids"]) == ["clip-x"] and len(shard["pixels"]) == 30


def test_a_shard_is_rebuilt_when_its_inputs_change_or_it_lacks_its_videos(corpus, tmp_path):
    import shutil

    data = tmp_path / "corpus"
    shutil.copytree(corpus, data)
    out = tmp_path / "cache"
    first = extract_corpus(data, out, config=CONFIG, progress=False)
    assert first.ok == list(GOOD)
    write_video(data / "clip-b.mp4", moving_square(40, seed=7))  # replaced by a longer video
    second = extract_corpus(data, out, config=CONFIG, progress=False)
    assert second.rebuilt and second.num_frames == first.num_frames - 28 + 40
    assert not extract_corpus(data, out, config=CONFIG, progress=False).rebuilt
    with np.load(second.shard_path) as shard:  # a shard swapped under its report
        partial = {k: shard[k] for k in shard.files}
    partial["ids"], partial["lengths"] = partial["ids"][:1], partial["lengths"][:1]
    np.savez(second.shard_path, **partial)
    third = extract_corpus(data, out, config=CONFIG, progress=False)
    assert third.rebuilt and third.ok == list(GOOD) and third.num_frames == second.num_frames
