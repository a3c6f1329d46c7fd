"""Tracking through a whole clip, forward and backward, for videos known in advance.

The environments see one frame at a time; a video is known whole, so its K slots can each hold
one point for as long as the point can be followed, as the paper's tracker does. The steps:

1. Dense flow both ways between consecutive frames: forward ``t -> t+1`` and backward
   ``t+1 -> t``.
2. Candidate points are sampled in the foreground of query frames spread over the clip (every
   ``motion_window`` frames and the last) and each is tracked from its query frame forward to
   the end and backward to the start, by the flow at its position. A step is kept while the
   forward and backward flow agree (the forward-backward check: the point, moved forward then
   back, lands within ``clip_fb_tolerance`` pixels plus 10% of the motion of where it
   started) and the point stays in the frame; the first failure ends the candidate there, in
   that direction. Each candidate is thus one trajectory over a contiguous span of frames.
3. Each slot, in turn, takes at its first uncovered frame the available candidate that reaches
   furthest, preferring candidates that move (position spread at least ``min_motion_std`` over
   their span) and that are at least ``min_distance`` from the points the other slots hold
   there, and among equals the one that moves most (a motion mask holds a halo of slower
   pixels around a moving object); it keeps that point to the end of its span, then takes
   the next. A point is therefore replaced only where it is truly lost.

The tokens are then cut exactly as in the step-by-step extractor (patches of the forward flow
around each point's position in o_{t-1}); only the choice of points differs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drp_envs.atomic.config import AtomicConfig
from drp_envs.atomic.tracker import _greedy_far

CANDIDATES_PER_SLOT = 3  # candidates sampled per slot at each query frame


@dataclass(frozen=True)
class ClipTracks:
    """The slots' points in every frame of a clip.

    Attributes:
        positions: float32 [T, K, 2], (x, y) in pixels (0 where invalid).
        valid: bool [T, K], whether slot k holds a point in frame t.
        point_ids: int64 [T, K], the candidate each slot holds (-1 where invalid); a slot keeps
            one point exactly while its id stays the same.
    """

    positions: np.ndarray
    valid: np.ndarray
    point_ids: np.ndarray


def sample_flow(flow: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``flow`` [S, S, 2] at ``points`` [N, 2] (clamped to the frame)."""
    s = flow.shape[0]
    x = np.clip(points[:, 0], 0, s - 1)
    y = np.clip(points[:, 1], 0, s - 1)
    x0 = np.minimum(np.floor(x).astype(np.intp), s - 2)
    y0 = np.minimum(np.floor(y).astype(np.intp), s - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = flow[y0, x0] * (1 - fx) + flow[y0, x0 + 1] * fx
    bottom = flow[y0 + 1, x0] * (1 - fx) + flow[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _follow(
    start: np.ndarray, along: np.ndarray, check: np.ndarray, size: int, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Move ``start`` [N, 2] by each flow of ``along`` [L, S, S, 2] in turn, checking each step
    with the opposite flow ``check`` [L, S, S, 2]. Returns positions [L, N, 2] and how many
    steps [N] each point survived."""
    n = len(start)
    out = np.zeros((len(along), n, 2), np.float32)
    alive = np.ones(n, bool)
    survived = np.zeros(n, np.int64)
    p = start.astype(np.float32)
    half = 0.5 * (size - 1)
    for i in range(len(along)):
        forward = sample_flow(along[i], p)
        q = p + forward
        back = sample_flow(check[i], q)
        residual = forward + back
        allowed = tolerance**2 + 0.01 * ((forward**2).sum(1) + (back**2).sum(1))
        ok = (residual**2).sum(1) <= allowed
        ok &= np.all(np.abs(q - half) <= half, axis=1)
        alive &= ok
        survived += alive
        p = np.where(alive[:, None], q, p)
        out[i] = p
    return out, survived


def _candidates(
    foreground: np.ndarray, count: int, min_distance: float, rng: np.random.Generator
) -> np.ndarray:
    pixels = np.flatnonzero(foreground)
    if pixels.size == 0:
        return np.zeros((0, 2), np.float32)
    pixels = pixels[rng.permutation(pixels.size)]
    size = foreground.shape[1]
    x, y = (pixels % size).astype(np.float32), (pixels // size).astype(np.float32)
    kept = _greedy_far(x, y, count, np.zeros((0, 2), np.float32), max(min_distance, 0.5))
    return np.stack([x[kept], y[kept]], axis=1)


def track_clip(
    forward: np.ndarray,
    backward: np.ndarray,
    foreground: np.ndarray,
    config: AtomicConfig,
    seed: int | None = 0,
) -> ClipTracks:
    """The slots' tracks through a clip of T frames (see the module docstring).

    Args:
        forward: float32 [T-1, S, S, 2], flow t -> t+1.
        backward: float32 [T-1, S, S, 2], flow t+1 -> t.
        foreground: bool [T, S, S], where points may be sampled in each frame.
        config: K, ``motion_window`` (query spacing), ``min_motion_std``, ``min_distance``,
            ``clip_fb_tolerance``.
        seed: seeds the candidate sampling.
    """
    t_len, s = len(foreground), config.image_size
    k = config.num_points
    rng = np.random.default_rng(seed)
    queries = sorted(set(range(0, t_len, config.motion_window)) | {t_len - 1})
    spans, tracks = [], []  # per candidate: (first, last) frame, positions [T, 2]
    for q in queries:
        start = _candidates(foreground[q], CANDIDATES_PER_SLOT * k, config.min_distance, rng)
        if not len(start):
            continue
        track = np.zeros((t_len, len(start), 2), np.float32)
        track[q] = start
        tol = config.clip_fb_tolerance
        ahead, n_ahead = _follow(start, forward[q:], backward[q:], s, tol)
        track[q + 1 :] = ahead
        behind, n_behind = _follow(start, backward[:q][::-1], forward[:q][::-1], s, tol)
        track[:q] = behind[::-1]
        for c in range(len(start)):
            spans.append((q - int(n_behind[c]), q + int(n_ahead[c])))
            tracks.append(track[:, c])
    n = len(spans)
    first = np.array([a for a, _ in spans], np.int64)
    last = np.array([b for _, b in spans], np.int64)
    paths = np.stack(tracks) if n else np.zeros((0, t_len, 2), np.float32)  # [N, T, 2]
    spread = np.zeros(n)
    for c in range(n):
        part = paths[c, first[c] : last[c] + 1]
        spread[c] = np.sqrt(part.var(axis=0).sum())
    short = last - first + 1 < config.motion_window
    moving = short | (spread >= config.min_motion_std)
    # Among equals, the candidate that moves most (the motion mask's halo moves less).
    tie = spread / (spread.max() + 1.0) if n else spread
    positions = np.zeros((t_len, k, 2), np.float32)
    valid = np.zeros((t_len, k), bool)
    ids = np.full((t_len, k), -1, np.int64)
    used = np.zeros(n, bool)
    min_d2 = config.min_distance**2
    for slot in range(k):
        t = 0
        while t < t_len:
            pick = -1
            if n:
                cover = ~used & (first <= t) & (last >= t)
                if cover.any() and min_d2 > 0 and valid[t].any():
                    taken = positions[t, valid[t]]
                    d2 = ((paths[:, t, None, :] - taken[None]) ** 2).sum(-1).min(1)
                    far = cover & (d2 >= min_d2)
                    cover = far if far.any() else cover
                if cover.any():
                    # Moving first, then the furthest reach, then the most motion.
                    score = (moving & cover) * (2 * t_len) + np.where(cover, last + tie, -1)
                    pick = int(np.argmax(score))
            if pick < 0:
                t += 1
                continue
            used[pick] = True
            span = slice(t, last[pick] + 1)
            positions[span, slot] = paths[pick, span]
            valid[span, slot] = True
            ids[span, slot] = pick
            t = last[pick] + 1
    return ClipTracks(positions, valid, ids)
