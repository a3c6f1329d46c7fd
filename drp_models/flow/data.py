"""Training and evaluation pairs for the learned flow: simulator renders with their exact flow.

Each pair is two consecutive frames of a simulated body at the stride of a DRP environment (one
agent step; Meta-World also at the corpus's stride of 3 steps) with, for both directions, the
simulator's exact flow (:func:`drp_envs.ground_truth.exact_flow`) and where that flow is
observable: a pixel counts as valid when its point lands inside the frame, in front of the
camera, on a pixel of the same body in the other frame, and the exact flow back from there
returns it within half a pixel (plus 5% of the motion). An occluded point fails the last two
tests. The foreground masks of both frames come along (the robot's pixels: the loss weighs them
up, the evaluation scores them, and training blanks the background with them as the
environments' ``flow_on_foreground`` does).

Bodies: the sources of :data:`drp_envs.sim_corpus.DEFAULT_SOURCES` (never an evaluation
target) with DMC Remastered's visual randomization, driven as the pre-training corpus drives
them (random or scripted behaviour, :class:`drp_envs.sim_corpus` policies); the sources named in
:data:`VALIDATION_BODIES` are kept out of training to choose models by. :func:`target_sources`
are the evaluation targets, for scoring only.

A set is one ``.npz`` per source under a folder (``data/flow`` by default, outside git);
:func:`build_pairs` skips sources already written, so an interrupted build resumes.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drp_envs.ground_truth import SceneGeometry, exact_flow, pixel_centres
from drp_envs.registration import DMCR_TASKS, METAWORLD_TASKS
from drp_envs.sim_corpus import DEFAULT_SOURCES, Source, check_sources, video_seed

# Non-target bodies held out of training (every source showing them): models are chosen by
# their error on the validation sources, one of each.
VALIDATION_BODIES: tuple[str, ...] = ("acrobot", "plate-slide")
VALIDATION_SOURCES: tuple[str, ...] = ("dmc-acrobot-swingup", "mw-plate-slide")
PAIR_KEYS = ("frames", "foreground", "flow", "valid", "stride")
FB_TOLERANCE = 0.5  # px: exact flow there and back must return this close (plus 5% of motion)


@dataclass(frozen=True)
class PairSet:
    """Frame pairs with exact flow both ways.

    Attributes:
        frames: uint8 [N, 2, S, S, 3], (frame t, frame t + stride).
        foreground: bool [N, 2, S, S], the robot's pixels of each frame.
        flow: float16 [N, 2, S, S, 2]: [:, 0] flow t -> t + stride on frame t's pixels,
            [:, 1] flow back on frame t + stride's pixels.
        valid: bool [N, 2, S, S], where each flow is observable (not occluded, in the frame).
        stride: int16 [N], agent steps between the two frames.
    """

    frames: np.ndarray
    foreground: np.ndarray
    flow: np.ndarray
    valid: np.ndarray
    stride: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    @classmethod
    def load(cls, path: str | Path) -> PairSet:
        with np.load(path) as npz:
            return cls(**{key: npz[key] for key in PAIR_KEYS})

    @classmethod
    def concat(cls, sets: Sequence[PairSet]) -> PairSet:
        return cls(*(np.concatenate([getattr(s, k) for s in sets]) for k in PAIR_KEYS))

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **{key: getattr(self, key) for key in PAIR_KEYS})
        os.replace(tmp, path)


def _validation_body(source: Source) -> bool:
    """Whether ``source`` shows a body of :data:`VALIDATION_BODIES` (a DMC domain, or the
    object of a family of Meta-World tasks such as plate-slide, plate-slide-back, ...)."""
    return any(source.domain == b or source.task.startswith(b) for b in VALIDATION_BODIES)


def training_sources() -> tuple[Source, ...]:
    """The corpus sources the flow is trained on: all but those of the validation bodies."""
    check_sources(DEFAULT_SOURCES)
    return tuple(s for s in DEFAULT_SOURCES if not _validation_body(s))


def validation_sources() -> tuple[Source, ...]:
    """Non-target corpus sources held out of training."""
    return tuple(s for s in DEFAULT_SOURCES if s.name in VALIDATION_SOURCES)


def target_sources() -> tuple[Source, ...]:
    """The evaluation targets (walker, hopper, cheetah, six Meta-World tasks) as the registered
    environments show them (DMC: the default visual factors): for scoring only."""
    dmc = [
        Source(f"target-{d}-{t}", "dmc", t, d, vary="default") for d, t in DMCR_TASKS.values()
    ]
    mw = [
        Source(f"target-{t.removesuffix('-v3')}", "metaworld", t) for t in METAWORLD_TASKS.values()
    ]
    return tuple(dmc + mw)


def pair_validity(
    flow: np.ndarray, back: np.ndarray, geometry: SceneGeometry, other: SceneGeometry
) -> np.ndarray:
    """bool [S, S]: where ``flow`` (on ``geometry``'s frame) is observable in ``other``'s frame,
    given the exact flow ``back`` on ``other``'s pixels (see the module docstring)."""
    s = flow.shape[0]
    grid = pixel_centres(s).reshape(s, s, 2)
    target = grid + flow
    inside = np.all((target >= -0.5) & (target <= s - 0.5), axis=-1)
    ix = np.clip(np.rint(target).astype(np.intp), 0, s - 1)
    landed = other.body_ids[ix[..., 1], ix[..., 0]]
    same = landed == geometry.body_ids
    residual = np.linalg.norm(flow + back[ix[..., 1], ix[..., 0]], axis=-1)
    returns = residual <= FB_TOLERANCE + 0.05 * np.linalg.norm(flow, axis=-1)
    return inside & same & returns


def _strides(source: Source) -> tuple[int, ...]:
    """Agent steps per pair: the environments' one step; Meta-World also the corpus's stride."""
    return (1, source.frame_stride) if source.frame_stride > 1 else (1,)


class _Episode:
    """One episode of a corpus recorder: its look, behaviour and steps drawn from ``rng``."""

    def __init__(self, recorder, rng: np.random.Generator) -> None:
        self.recorder = recorder
        _, self.info = recorder._reset(rng)
        self.act = recorder._policy(rng)
        self.over = False

    def advance(self, steps: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Frame and foreground after ``steps`` agent steps (None once the episode is over)."""
        rec, frame, mask = self.recorder, None, None
        for _ in range(steps):
            action = np.clip(self.act(self.info), rec.low, rec.high).astype(np.float32)
            frame, mask, _, terminated, truncated, self.info = rec.backend.step(action)
            self.over = self.over or terminated or truncated
            if self.over:
                return None, None
        return frame, mask


def source_pairs(
    source: Source, episodes: int, pairs_per_episode: int, seed: int, image_size: int = 64
) -> Iterator[tuple[int, PairSet]]:
    """Pairs of one source, an episode at a time: (episode index, its pairs).

    Each episode draws its look (DMC) and behaviour from its seed, skips a random number of
    steps, then records ``pairs_per_episode`` consecutive pairs at one stride (alternating over
    the source's strides).
    """
    from drp_envs.sim_corpus import _Recorder  # the corpus's backend and policies

    recorder = _Recorder(source, image_size)
    backend = recorder.backend
    strides = _strides(source)
    try:
        for episode in range(episodes):
            rng = np.random.default_rng(video_seed(seed, source.name, episode))
            run = _Episode(recorder, rng)
            stride = strides[episode % len(strides)]
            frame, mask = run.advance(int(rng.integers(1, 40)))
            if run.over:
                continue
            geometry, poses = backend.scene_geometry(), backend.body_poses()
            out = {key: [] for key in PAIR_KEYS}
            for _ in range(pairs_per_episode):
                next_frame, next_mask = run.advance(stride)
                if run.over:
                    break
                next_geometry, next_poses = backend.scene_geometry(), backend.body_poses()
                fwd = exact_flow(geometry, poses, next_poses, next_geometry.camera)
                bwd = exact_flow(next_geometry, next_poses, poses, geometry.camera)
                out["frames"].append(np.stack([frame, next_frame]))
                out["foreground"].append(np.stack([mask, next_mask]))
                out["flow"].append(np.stack([fwd, bwd]).astype(np.float16))
                out["valid"].append(
                    np.stack([
                        pair_validity(fwd, bwd, geometry, next_geometry),
                        pair_validity(bwd, fwd, next_geometry, geometry),
                    ])
                )
                out["stride"].append(stride)
                frame, mask, geometry, poses = next_frame, next_mask, next_geometry, next_poses
            if out["frames"]:
                yield episode, PairSet(
                    np.stack(out["frames"]),
                    np.stack(out["foreground"]).astype(bool),
                    np.stack(out["flow"]),
                    np.stack(out["valid"]),
                    np.asarray(out["stride"], np.int16),
                )
    finally:
        recorder.close()


def build_pairs(
    sources: Sequence[Source],
    out_dir: str | Path,
    episodes: int,
    pairs_per_episode: int,
    seed: int,
    progress: bool = True,
) -> list[Path]:
    """Render each source's pairs into ``out_dir/<source>.npz`` (a source already there is
    left as is). Returns the files, in source order."""
    from tqdm import tqdm

    os.environ.setdefault("MUJOCO_GL", "egl")
    out = Path(out_dir)
    paths = []
    for source in sources:
        path = out / f"{source.name}.npz"
        paths.append(path)
        if path.exists():
            continue
        parts = []
        bar = tqdm(total=episodes, desc=source.name, unit="episode", disable=not progress)
        for _, pairs in source_pairs(source, episodes, pairs_per_episode, seed):
            parts.append(pairs)
            bar.update()
        bar.close()
        if parts:
            PairSet.concat(parts).save(path)
    return paths


def load_pairs(paths: Sequence[str | Path]) -> PairSet:
    """The pairs of several files, concatenated."""
    return PairSet.concat([PairSet.load(p) for p in paths if Path(p).exists()])
