"""Random fixed-length windows of the atomic-action cache, as torch batches for pre-training.

:class:`ClipSampler` reads a cache folder written by ``drp extract``
(:mod:`drp_models.data.extract`, format :mod:`drp_models.data.shards`) and draws, per sample,
one video uniformly among those with at least ``seq_len`` frames and a uniform random window of
``seq_len`` contiguous frames in it (IPV/DRP on SSV2: one random 25-frame window per video).

The first step of a window keeps its tokens: index ``t0`` of a window carries ``u_{t0-1}``, the
motion ``o_{t0-1} -> o_{t0}`` measured when the whole video was extracted, which is real data
(only index 0 of a video, which has no previous frame, is all zero with mask 0). ``is_first``
marks the start of each window so that a recurrent model resets its state there.

Memory: shards are uncompressed npz files; their members are memory-mapped (``mmap=True``, the
default), so a corpus larger than RAM is served from the page cache and only the sampled windows
are read. ``mmap=False`` loads every shard into memory (faster for small corpora).
"""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path

import numpy as np
import torch

from drp_envs.atomic import FRAME_KEYS, AtomicConfig
from drp_models.data.extract import extract_corpus
from drp_models.data.shards import META_FILE, SHARD_GLOB, read_cache_config, read_shard


def _as_tensors(parts: dict[str, list[np.ndarray]]) -> dict[str, torch.Tensor]:
    """Windows of stored frames, stacked into the tensors a model reads: ``pixels`` uint8,
    ``atomic_flow`` and ``atomic_coords`` float32, ``atomic_mask`` bool, and ``is_first`` (True
    at each window's first step)."""
    batch_size, steps = len(parts["pixels"]), len(parts["pixels"][0])
    is_first = torch.zeros(batch_size, steps, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "pixels": torch.from_numpy(np.stack(parts["pixels"])),
        "atomic_flow": torch.from_numpy(np.stack(parts["atomic_flow"]).astype(np.float32)),
        "atomic_coords": torch.from_numpy(np.stack(parts["atomic_coords"]).astype(np.float32)),
        "atomic_mask": torch.from_numpy(np.stack(parts["atomic_mask"]).astype(bool)),
        "is_first": is_first,
    }


class ClipSampler:
    """Random ``seq_len``-frame windows of a cached corpus, as batches of torch tensors.

    Args:
        cache_dir: a folder written by ``drp extract`` (``meta.json`` + ``shard-*.npz``).
        seq_len: frames per window T (IPV/DRP: 25); shorter videos are never drawn.
        seed: base seed of the sampling stream.
        rank, world_size: this process's place in a distributed job; each rank draws from its
            own stream (seeded by ``(seed, rank)``), over all videos.
        mmap: memory-map the shards instead of loading them.
        videos: draw only the videos of these ids (e.g. the training part of the corpus's
            ``split.json``); every video stays readable by :meth:`window`. None: draw all.

    Raises:
        ValueError: no shard in ``cache_dir``, shards of different splits mixed, no video as
            long as ``seq_len``, or none of ``videos`` among them.
    """

    def __init__(
        self,
        cache_dir: str | Path,
        seq_len: int = 25,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        mmap: bool = True,
        videos: Collection[str] | None = None,
    ) -> None:
        if not isinstance(seq_len, int) or seq_len < 1:
            raise ValueError(f"seq_len must be an int >= 1, got {seq_len!r}")
        if not isinstance(world_size, int) or world_size < 1:
            raise ValueError(f"world_size must be an int >= 1, got {world_size!r}")
        if not isinstance(rank, int) or not 0 <= rank < world_size:
            raise ValueError(f"rank must be an int in [0, {world_size}), got {rank!r}")
        self.cache_dir = Path(cache_dir)
        self.seq_len = seq_len
        self.rank, self.world_size = rank, world_size
        self.config = read_cache_config(self.cache_dir)
        paths = sorted(self.cache_dir.glob(SHARD_GLOB))
        if not paths:
            raise ValueError(
                f"no shards ({SHARD_GLOB}) in {self.cache_dir}: build them with "
                f"`drp extract --data VIDEOS --out {self.cache_dir}`"
            )
        splits = {p.name.split("-of-")[1] for p in paths}
        if len(splits) > 1:
            raise ValueError(
                f"{self.cache_dir} mixes shards of different --num-shards ({sorted(splits)}); "
                "keep one split per cache folder"
            )
        self._shards = [read_shard(p, mmap) for p in paths]
        self._check_shapes(paths)
        ids, labels, index = [], [], []
        for s, shard in enumerate(self._shards):
            spans = zip(shard["offsets"], shard["lengths"], strict=True)
            for v, (offset, length) in enumerate(spans):
                if length >= seq_len:
                    ids.append(str(shard["ids"][v]))
                    labels.append(str(shard["labels"][v]) or None)
                    index.append((s, int(offset), int(length)))
        if len(set(ids)) != len(ids):
            raise ValueError(f"{self.cache_dir} holds a video id in more than one shard")
        if not ids:
            lengths = [int(n) for shard in self._shards for n in shard["lengths"]]
            raise ValueError(
                f"no video in {self.cache_dir} has >= seq_len={seq_len} frames "
                f"({len(lengths)} videos, longest {max(lengths, default=0)})"
            )
        self.ids: list[str] = ids
        self.labels: list[str | None] = labels
        self._index = np.array(index, dtype=np.int64)
        wanted = None if videos is None else set(videos)
        drawn = range(len(ids)) if wanted is None else [
            i for i, video_id in enumerate(ids) if video_id in wanted]
        if not drawn:
            raise ValueError(f"none of the {len(videos or ())} videos to draw is among the "
                             f"{len(ids)} videos of {self.cache_dir} with >= seq_len={seq_len} "
                             "frames (a split.json of another corpus?)")
        self._drawn = np.asarray(drawn, dtype=np.int64)
        self._rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(rank,)))

    def _check_shapes(self, paths: list[Path]) -> None:
        for path, shard in zip(paths, self._shards, strict=True):
            self.config.spec.check_arrays(shard, lead=1, pixels=True,
                                          where=f"{path.name} (against {META_FILE})")

    @property
    def num_videos(self) -> int:
        """Videos drawn: long enough, and among ``videos`` where it was given."""
        return len(self._drawn)

    def state_dict(self) -> dict:
        """The sampling stream's state, for resuming a run where it stopped."""
        return {
            "bit_generator": self._rng.bit_generator.state,
            "seq_len": self.seq_len,
            "num_videos": self.num_videos,
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue the stream saved by :meth:`state_dict` (on the same cache and seq_len)."""
        found = (state.get("seq_len"), state.get("num_videos"))
        if found != (self.seq_len, self.num_videos):
            raise ValueError(
                f"sampler state is for (seq_len, num_videos) = {found}, this sampler has "
                f"{(self.seq_len, self.num_videos)}"
            )
        self._rng.bit_generator.state = state["bit_generator"]

    def video_length(self, index: int) -> int:
        """Frames of video ``index``."""
        return int(self._index[index, 2])

    def video(self, index: int) -> dict[str, np.ndarray]:
        """All frames and tokens of video ``index`` (numpy, as stored)."""
        shard, offset, length = self._index[index]
        return {k: np.asarray(self._shards[shard][k][offset : offset + length]) for k in FRAME_KEYS}

    def sample(self, batch_size: int) -> dict[str, torch.Tensor | list]:
        """A batch of random windows.

        Returns:
            ``pixels`` uint8 [B, T, S, S, 3], ``atomic_flow`` float32 [B, T, K, P, P, 2],
            ``atomic_coords`` float32 [B, T, K, 2], ``atomic_mask`` bool [B, T, K],
            ``is_first`` bool [B, T] (True at t=0), ``label`` list of B labels (str or None),
            ``video_index`` int64 [B] and ``start`` int64 [B] (where each window was cut).
        """
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        t = self.seq_len
        videos = self._drawn[self._rng.integers(self.num_videos, size=batch_size)]
        lengths = self._index[videos, 2]
        starts = self._rng.integers(lengths - t + 1)  # uniform in [0, length - T]
        parts: dict[str, list[np.ndarray]] = {k: [] for k in FRAME_KEYS}
        for video, start in zip(videos, starts, strict=True):
            shard, offset, _ = self._index[video]
            for key in FRAME_KEYS:
                parts[key].append(self._shards[shard][key][offset + start : offset + start + t])
        return {
            **_as_tensors(parts),
            "label": [self.labels[v] for v in videos],
            "video_index": torch.from_numpy(videos.astype(np.int64)),
            "start": torch.from_numpy(starts.astype(np.int64)),
        }

    def window(self, index: int, start: int) -> dict[str, torch.Tensor]:
        """The ``seq_len`` frames of video ``index`` from ``start``, as a batch of one clip
        (the arrays of :meth:`sample`)."""
        shard, offset, _ = self._index[index]
        stop = offset + start + self.seq_len
        return _as_tensors({k: [self._shards[shard][k][offset + start : stop]] for k in FRAME_KEYS})

    @classmethod
    def from_data(
        cls,
        path: str | Path,
        cache_dir: str | Path | None = None,
        seq_len: int = 25,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        config: AtomicConfig | None = None,
        min_frames: int | None = None,
        progress: bool = True,
        mmap: bool = True,
    ) -> ClipSampler:
        """A sampler over ``path``: a cache folder, or raw videos extracted into ``cache_dir``.

        Raw videos are extracted in one shard (with ``min_frames`` defaulting to ``seq_len``)
        unless ``cache_dir`` already holds a finished shard. For a large corpus run
        ``drp extract --shard i --num-shards n`` in parallel first and pass the cache folder.

        Args:
            path: a cache folder (with ``meta.json``) or a corpus of videos.
            cache_dir: where to extract raw videos (default ``<path>/.drp-cache``, or
                ``.<name>.drp-cache`` beside a single video file; hidden, so corpus discovery
                skips it).
            config: atomic-action settings for extraction (default :class:`AtomicConfig`).
            Other arguments: as for :class:`ClipSampler` and ``extract_corpus``.
        """
        path = Path(path)
        default = (
            path.with_name(f".{path.name}.drp-cache") if path.is_file() else path / ".drp-cache"
        )
        cache = default if cache_dir is None else Path(cache_dir)
        if (path / META_FILE).is_file():
            cache = path
        elif not any(cache.glob(SHARD_GLOB)):
            extract_corpus(
                path,
                cache,
                config=config,
                min_frames=seq_len if min_frames is None else min_frames,
                seed=seed,
                progress=progress,
            )
        if config is not None and read_cache_config(cache) != config:
            raise ValueError(
                f"the cache {cache} was built with {read_cache_config(cache)}, not {config}"
            )
        return cls(cache, seq_len=seq_len, seed=seed, rank=rank, world_size=world_size, mmap=mmap)
