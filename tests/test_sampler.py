"""ClipSampler: random contiguous windows of the atomic-action cache as torch batches."""

import json

import cv2
import numpy as np
import pytest
import torch

from drp_envs.atomic import AtomicConfig
from drp_models.data.extract import extract_corpus
from drp_models.data.sampler import ClipSampler
from drp_models.data.video_io import read_video, write_video

CONFIG = AtomicConfig(num_points=4, patch_size=8, image_size=32)
LENGTHS = {"long": 40, "mid": 30, "exact": 12, "short": 8}
SEQ = 12


def moving_object(num_frames: int, seed: int) -> np.ndarray:
    """A textured square moving over a textured background; no two frames are equal."""
    rng = np.random.default_rng(seed)
    background = cv2.GaussianBlur(rng.integers(0, 255, (64, 64, 3)).astype(np.uint8), (5, 5), 0)
    thing = rng.integers(60, 255, (20, 20, 3)).astype(np.uint8)
    frames = np.repeat(background[None], num_frames, axis=0)
    for t in range(num_frames):
        x, y = 2 + (2 * t) % 40, 10 + t % 9
        frames[t, y : y + 20, x : x + 20] = thing
    return frames


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    root = tmp_path_factory.mktemp("videos")
    for i, (video_id, length) in enumerate(LENGTHS.items()):
        write_video(root / f"{video_id}.mkv", moving_object(length, seed=i))  # lossless
    (root / "labels.json").write_text(json.dumps({"long": "fish", "mid": "finger"}))
    return root


@pytest.fixture(scope="module")
def cache(videos, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache")
    for shard in range(2):
        extract_corpus(
            videos, out, shard=shard, num_shards=2, config=CONFIG, min_frames=4, progress=False
        )
    return out


def test_batch_shapes_and_dtypes(cache):
    sampler = ClipSampler(cache, seq_len=SEQ, seed=0)
    batch = sampler.sample(5)
    b, t, k, p, s = 5, SEQ, 4, 8, 32
    expected = {
        "pixels": ((b, t, s, s, 3), torch.uint8),
        "atomic_flow": ((b, t, k, p, p, 2), torch.float32),
        "atomic_coords": ((b, t, k, 2), torch.float32),
        "atomic_mask": ((b, t, k), torch.bool),
        "is_first": ((b, t), torch.bool),
    }
    for key, (shape, dtype) in expected.items():
        assert tuple(batch[key].shape) == shape and batch[key].dtype == dtype, key
    assert batch["is_first"][:, 0].all() and not batch["is_first"][:, 1:].any()
    assert len(batch["label"]) == b
    assert set(batch["label"]) <= {"fish", "finger", None}
    assert torch.isfinite(batch["atomic_flow"]).all()
    assert ((batch["atomic_mask"] == 0) | (batch["atomic_mask"] == 1)).all()


def test_only_long_enough_videos_are_sampled(cache):
    sampler = ClipSampler(cache, seq_len=SEQ)
    assert sampler.num_videos == 3  # "short" (8 < 12 frames) is in the cache but never drawn
    assert sorted(sampler.ids) == ["exact", "long", "mid"]
    assert dict(zip(sampler.ids, sampler.labels, strict=True)) == {
        "exact": None,
        "long": "fish",
        "mid": "finger",
    }
    assert sampler.config == CONFIG
    with pytest.raises(ValueError, match="seq_len=50"):
        ClipSampler(cache, seq_len=50)


def test_windows_are_contiguous_frames_of_one_video(cache, videos):
    sampler = ClipSampler(cache, seq_len=SEQ, seed=1)
    batch = sampler.sample(32)
    for i in range(32):
        index, start = int(batch["video_index"][i]), int(batch["start"][i])
        video = sampler.video(index)
        assert 0 <= start <= len(video["pixels"]) - SEQ
        window = slice(start, start + SEQ)
        np.testing.assert_array_equal(batch["pixels"][i].numpy(), video["pixels"][window])
        np.testing.assert_array_equal(
            batch["atomic_flow"][i].numpy(), video["atomic_flow"][window].astype(np.float32)
        )
        np.testing.assert_array_equal(batch["atomic_mask"][i].numpy(), video["atomic_mask"][window])
        assert batch["label"][i] == sampler.labels[index]
    # the stored pixels are the decoded video, so a window is real consecutive frames
    decoded = read_video(videos / "long.mkv", image_size=32)
    np.testing.assert_array_equal(sampler.video(sampler.ids.index("long"))["pixels"], decoded)
    assert len(set(batch["start"].tolist())) > 1 and len(set(batch["video_index"].tolist())) == 3


def test_window_start_keeps_its_tokens(cache):
    sampler = ClipSampler(cache, seq_len=SEQ, seed=2)
    batch = sampler.sample(64)
    later = batch["start"] > 0
    assert later.any()
    # a window cut inside a video carries u_{t0-1} at its first step (not zeroed) ...
    assert batch["atomic_mask"][later, 0].sum() > 0
    # ... while index 0 of a video has no previous frame
    assert batch["atomic_mask"][~later, 0].sum() == 0


def test_sampling_is_deterministic_and_rank_dependent(cache):
    def draw(**kwargs):
        return ClipSampler(cache, seq_len=SEQ, **kwargs).sample(16)

    a, b = draw(seed=7), draw(seed=7)
    for key in ("pixels", "atomic_flow", "video_index", "start"):
        assert torch.equal(a[key], b[key])
    other_rank = draw(seed=7, rank=1, world_size=2)
    other_seed = draw(seed=8)
    for other in (other_rank, other_seed):
        assert not (
            torch.equal(a["start"], other["start"])
            and torch.equal(a["video_index"], other["video_index"])
        )
    loaded = ClipSampler(cache, seq_len=SEQ, seed=7, mmap=False).sample(16)
    assert torch.equal(a["atomic_flow"], loaded["atomic_flow"])
    with pytest.raises(ValueError, match="rank"):
        ClipSampler(cache, rank=2, world_size=2)


def test_from_data_extracts_raw_videos_once(videos, tmp_path):
    cache = tmp_path / "cache"
    sampler = ClipSampler.from_data(
        videos, cache_dir=cache, seq_len=SEQ, config=CONFIG, progress=False
    )
    assert sampler.num_videos == 3 and sampler.sample(2)["pixels"].shape[1] == SEQ
    shard = next(cache.glob("shard-*.npz"))
    stamp = shard.stat().st_mtime_ns
    again = ClipSampler.from_data(videos, cache_dir=cache, seq_len=SEQ, progress=False)
    assert again.num_videos == 3 and shard.stat().st_mtime_ns == stamp
    assert ClipSampler.from_data(cache, seq_len=SEQ).num_videos == 3  # a cache folder as is


def test_missing_shards_give_a_clear_error(cache, tmp_path):
    with pytest.raises(ValueError, match="meta.json"):
        ClipSampler(tmp_path)
    (tmp_path / "meta.json").write_text((cache / "meta.json").read_text())
    with pytest.raises(ValueError, match="no shards"):
        ClipSampler(tmp_path)


def test_state_dict_resumes_the_stream(cache):
    sampler = ClipSampler(cache, seq_len=SEQ, seed=5)
    sampler.sample(3)
    state = sampler.state_dict()
    expected = sampler.sample(4)
    resumed = ClipSampler(cache, seq_len=SEQ, seed=99)
    resumed.load_state_dict(state)
    got = resumed.sample(4)
    assert torch.equal(got["video_index"], expected["video_index"])
    assert torch.equal(got["start"], expected["start"])
    with pytest.raises(ValueError, match="seq_len"):
        ClipSampler(cache, seq_len=SEQ - 1).load_state_dict(state)
