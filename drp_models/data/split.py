"""The held-out split of a corpus (``split.json``): the videos pre-training trains on and the
videos it keeps for validation.

Two kinds of videos are held out:

* held-out sources: every video of a few whole bodies (a dm_control domain with all its tasks,
  a Meta-World task and its objects), chosen from the seed: validation on them measures how
  the model does on bodies it never saw;
* held-out episodes: a share of the videos of every training source, its policies in turn,
  chosen from the seed: validation on them measures fit on unseen episodes of the bodies
  trained on.

``drp videos`` writes ``split.json`` beside the videos (:func:`make_split`,
:func:`write_split`); ``drp extract`` copies it beside the cache's ``meta.json``
(:func:`carry_split`), and :func:`read_split` reads it from either folder::

    split = read_split("data/cache")
    split.train, split.validation, split.part_of("mw-push-3")
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from drp_models.runtime.atomic_write import write_text

SPLIT_FILE = "split.json"
SPLIT_FORMAT = 1
HELD_OUT_BODIES = 2  # whole bodies held out per simulator (at most all but one of them)
HELD_OUT_EPISODES = 0.1  # share of each training source's videos held out
PARTS = ("train", "held_out_episodes", "held_out_sources")


@dataclass(frozen=True)
class Clip:
    """What the split needs to know of one video.

    Attributes:
        source: the source that rendered it (e.g. ``"mw-push"``).
        body: what it shows; all sources of one body go to the same side.
        group: bodies are held out per group (the simulator), so each group keeps bodies on
            both sides.
        policy: the behaviour that made it; a source's policies share its held-out episodes.
    """

    source: str
    body: str
    group: str
    policy: str


@dataclass(frozen=True)
class CorpusSplit:
    """A corpus's split into training videos and two held-out parts (video ids, sorted).

    Attributes:
        seed: the seed the held-out videos were drawn from.
        held_out_bodies: the bodies whose sources are held out whole.
        held_out_sources: those sources.
        train: ids pre-training may train on.
        held_out_episodes: ids of held-out episodes of the training sources.
        held_out_sources_videos: ids of every video of the held-out sources.
    """

    seed: int
    held_out_bodies: tuple[str, ...]
    held_out_sources: tuple[str, ...]
    train: tuple[str, ...]
    held_out_episodes: tuple[str, ...]
    held_out_sources_videos: tuple[str, ...]

    @property
    def validation(self) -> tuple[str, ...]:
        """Every held-out id: the held-out episodes, then the held-out sources' videos."""
        return self.held_out_episodes + self.held_out_sources_videos

    def part_of(self, video_id: str) -> str | None:
        """``"train"``, ``"held_out_episodes"``, ``"held_out_sources"``, or ``None`` for an id
        the split does not list."""
        for part, ids in zip(PARTS, self._parts(), strict=True):
            if video_id in ids:
                return part
        return None

    def _parts(self) -> tuple[frozenset[str], ...]:
        return tuple(frozenset(ids) for ids in (
            self.train, self.held_out_episodes, self.held_out_sources_videos))


def _rank(seed: int, key: str) -> bytes:
    return hashlib.sha256(f"split:{seed}:{key}".encode()).digest()


def make_split(
    clips: Mapping[str, Clip],
    seed: int = 0,
    held_out_bodies: int = HELD_OUT_BODIES,
    held_out_episodes: float = HELD_OUT_EPISODES,
) -> CorpusSplit:
    """The split of the videos ``clips`` ({video id: :class:`Clip`}), a fixed function of them
    and ``seed``.

    In each group, the ``held_out_bodies`` bodies that rank first by a hash of (seed, body)
    are held out whole (never the group's last body). Of each remaining source's n videos,
    ``floor(n * held_out_episodes)`` (at least one where it has two or more) are held-out
    episodes: its policies take turns, each giving its videos in the order of a hash of
    (seed, id).
    """
    if isinstance(held_out_bodies, bool) or not isinstance(held_out_bodies, int) \
            or held_out_bodies < 0:
        raise ValueError(f"held_out_bodies must be an int >= 0, got {held_out_bodies!r}")
    if not 0 <= held_out_episodes < 1:
        raise ValueError(f"held_out_episodes must be in [0, 1), got {held_out_episodes!r}")
    bodies: dict[str, set[str]] = {}
    for clip in clips.values():
        bodies.setdefault(clip.group, set()).add(clip.body)
    held_bodies: set[str] = set()
    for names in bodies.values():
        ranked = sorted(names, key=lambda body: _rank(seed, body))
        held_bodies.update(ranked[: min(held_out_bodies, len(ranked) - 1)])
    trained: dict[str, dict[str, list[str]]] = {}  # source -> policy -> ids
    held_sources, held_videos = set(), []
    for video_id, clip in clips.items():
        if clip.body in held_bodies:
            held_sources.add(clip.source)
            held_videos.append(video_id)
        else:
            trained.setdefault(clip.source, {}).setdefault(clip.policy, []).append(video_id)
    episodes: list[str] = []
    for policies in trained.values():
        ranked = [sorted(ids, key=lambda video_id: _rank(seed, video_id))
                  for _, ids in sorted(policies.items())]
        # the policies take turns, so the held-out episodes cover them evenly
        order = [ids[k] for k in range(max(map(len, ranked))) for ids in ranked if k < len(ids)]
        count = int(len(order) * held_out_episodes)
        if held_out_episodes > 0 and len(order) >= 2:
            count = max(count, 1)
        episodes += order[:count]
    held = set(episodes) | set(held_videos)
    return CorpusSplit(
        seed=seed,
        held_out_bodies=tuple(sorted(held_bodies)),
        held_out_sources=tuple(sorted(held_sources)),
        train=tuple(sorted(v for v in clips if v not in held)),
        held_out_episodes=tuple(sorted(episodes)),
        held_out_sources_videos=tuple(sorted(held_videos)),
    )


def split_json(split: CorpusSplit) -> dict:
    """What ``split.json`` holds of ``split``."""
    return {
        "format": SPLIT_FORMAT,
        "seed": split.seed,
        "held_out_bodies": list(split.held_out_bodies),
        "held_out_sources": list(split.held_out_sources),
        "counts": {part: len(ids) for part, ids in zip(PARTS, split._parts(), strict=True)},
        "train": list(split.train),
        "held_out_episodes": list(split.held_out_episodes),
        "held_out_sources_videos": list(split.held_out_sources_videos),
    }


def write_split(folder: str | Path, split: CorpusSplit) -> Path:
    """Write ``split.json`` into ``folder`` (atomically); returns its path."""
    return write_text(Path(folder) / SPLIT_FILE, json.dumps(split_json(split), indent=1) + "\n")


def _strings(stored: dict, key: str, path: Path) -> tuple[str, ...]:
    value = stored.get(key)
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{path}: {key!r} must be a list of strings")
    return tuple(value)


def read_split(path: str | Path) -> CorpusSplit:
    """The split in ``path``: a ``split.json`` file, or a corpus or cache folder holding one.

    Raises:
        ValueError: no split there, or a file that is not a split of this format.
    """
    path = Path(path)
    if path.is_dir():
        path = path / SPLIT_FILE
    if not path.is_file():
        raise ValueError(f"no {SPLIT_FILE} at {path.parent}: render the corpus with `drp videos`"
                         " (it writes one) or copy a split there")
    try:
        stored = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(stored, dict) or stored.get("format") != SPLIT_FORMAT:
        raise ValueError(f"{path} is not a corpus split of format {SPLIT_FORMAT}")
    seed = stored.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"{path}: 'seed' must be an int")
    split = CorpusSplit(
        seed=seed,
        held_out_bodies=_strings(stored, "held_out_bodies", path),
        held_out_sources=_strings(stored, "held_out_sources", path),
        train=_strings(stored, "train", path),
        held_out_episodes=_strings(stored, "held_out_episodes", path),
        held_out_sources_videos=_strings(stored, "held_out_sources_videos", path),
    )
    parts = split._parts()
    if sum(len(p) for p in parts) != len(frozenset().union(*parts)):
        raise ValueError(f"{path}: a video is listed in more than one part of the split")
    return split


def carry_split(data: str | Path | Sequence, cache_dir: str | Path) -> Path | None:
    """Copy the ``split.json`` of the corpus folder ``data`` beside the cache's ``meta.json``
    (what ``drp extract`` does after each shard); ``None`` when ``data`` has none (other
    corpora, a single video, a list of records)."""
    if not isinstance(data, str | Path) or not (Path(data) / SPLIT_FILE).is_file():
        return None
    source = Path(data) / SPLIT_FILE
    read_split(source)  # a broken split fails here, not when pre-training reads the cache
    target = Path(cache_dir) / SPLIT_FILE
    text = source.read_text()
    if not target.is_file() or target.read_text() != text:
        write_text(target, text)
    return target
