"""Keypoint tracking with resampling (Algorithm 1 line 7; CoTracker in the paper).

Each of the K slots holds one trajectory: a slot keeps its point while the point is tracked,
stays in the foreground and keeps moving, so the token index of a slot follows one local motion
over time (the DAE's inter-frame attention runs along it). A point is dropped when Lucas-Kanade
loses it (status 0, outside the frame, forward-backward error too high), when it leaves the
foreground, or when its positions over ``motion_window`` frames vary too little; the free slot
is refilled in the same call, inside the foreground.

Sampling: good features (``cv2.goodFeaturesToTrack`` with the foreground as mask, at least
``min_distance`` from the other points), a seeded random draw among them; if the foreground has
too few features, random foreground pixels (still ``min_distance`` apart, then at any distance).
An empty foreground gives no points: the slots stay masked (atomic_mask 0) rather than falling
back to the background, whose motion is not the agent's.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

from drp_envs.atomic.config import AtomicConfig


class PointTracker(Protocol):
    """Keeps K point slots on the foreground of a frame sequence.

    Call order per transition: ``select(frame_t, foreground_t)`` then
    ``advance(frame_t, frame_t+1)``.
    """

    def reset(self, rng: np.random.Generator) -> None:
        """Forget every point; later sampling draws from ``rng``."""

    def select(self, frame: np.ndarray, foreground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drop invalid points, refill free slots in ``foreground`` (bool [H, W]) of ``frame``.

        Returns positions float32 [K, 2] ((x, y) pixels in ``frame``) and valid bool [K].
        """

    def advance(self, frame: np.ndarray, next_frame: np.ndarray) -> None:
        """Move the selected points from ``frame`` to ``next_frame``."""


class LKTracker:
    """Good features + pyramidal Lucas-Kanade with forward-backward check and resampling.

    Args:
        config: the extractor's configuration (K, window, thresholds).
    """

    def __init__(self, config: AtomicConfig) -> None:
        self.config = config
        k, w = config.num_points, config.motion_window
        self._lk_params = {
            "winSize": (config.lk_window, config.lk_window),
            "maxLevel": config.lk_levels,
            "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03),
        }
        self._pos = np.zeros((k, 2), np.float32)
        self._valid = np.zeros(k, bool)
        self._age = np.zeros(k, np.int64)
        self._history = np.zeros((w, k, 2), np.float32)  # ring buffer of recent positions
        self._tick = 0
        self._resampled = np.zeros(k, bool)
        self._rng = np.random.default_rng(0)

    @property
    def ages(self) -> np.ndarray:
        """int [K]: frames each slot's current point has been tracked (0 if empty)."""
        return np.where(self._valid, self._age, 0)

    @property
    def resampled(self) -> np.ndarray:
        """bool [K]: slots given a new point by the last :meth:`select`."""
        return self._resampled.copy()

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._valid[:] = False
        self._age[:] = 0
        self._resampled[:] = False
        self._tick = 0

    def select(self, frame: np.ndarray, foreground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        size = self.config.image_size
        valid = self._valid
        # Left the foreground?
        ix = np.clip(np.rint(self._pos).astype(np.intp), 0, size - 1)
        valid &= foreground[ix[:, 1], ix[:, 0]]
        # Record the positions; judge the motion of points tracked a full window.
        slot = self._tick % self.config.motion_window
        self._history[slot] = self._pos
        self._age += 1
        if self.config.min_motion_std > 0:
            judged = valid & (self._age >= self.config.motion_window)
            if judged.any():
                motion_std = np.sqrt(self._history.var(axis=0).sum(axis=1))
                valid &= ~(judged & (motion_std < self.config.min_motion_std))
        # Refill free slots.
        self._resampled = ~valid
        free = np.flatnonzero(~valid)
        if free.size:
            gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
            new = self._sample(gray, foreground, free.size, self._pos[valid])
            filled = free[: len(new)]
            self._pos[filled] = new
            valid[filled] = True
            self._age[filled] = 1
            self._history[slot, filled] = new
            self._resampled[free[len(new) :]] = False
        self._tick += 1
        return self._pos.copy(), valid.copy()

    def advance(self, frame: np.ndarray, next_frame: np.ndarray) -> None:
        idx = np.flatnonzero(self._valid)
        if idx.size == 0:
            return
        g0 = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(next_frame, cv2.COLOR_RGB2GRAY)
        p0 = self._pos[idx].reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, **self._lk_params)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, **self._lk_params)
        p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
        fb_error = np.sqrt(((back - p0.reshape(-1, 2)) ** 2).sum(axis=1))
        limit = self.config.image_size - 1
        inside = np.all((p1 >= 0) & (p1 <= limit), axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb_error <= self.config.fb_max_error)
        ok &= inside & np.isfinite(p1).all(axis=1)
        self._pos[idx] = np.where(ok[:, None], p1, self._pos[idx])
        self._valid[idx] = ok

    def _sample(
        self, gray: np.ndarray, foreground: np.ndarray, count: int, existing: np.ndarray
    ) -> np.ndarray:
        """Up to ``count`` new (x, y) points in ``foreground``, away from ``existing``."""
        cfg = self.config
        fg = foreground.astype(np.uint8)
        if not fg.any():
            return np.zeros((0, 2), np.float32)
        # The strongest corners may sit next to the existing points: ask for enough of them.
        corners = cv2.goodFeaturesToTrack(
            gray,
            maxCorners=count * cfg.candidate_factor + len(existing),
            qualityLevel=cfg.feature_quality,
            minDistance=cfg.min_distance,
            mask=fg,
        )
        chosen = np.zeros((0, 2), np.float32)
        if corners is not None:
            corners = corners.reshape(-1, 2).astype(np.float32)
            corners = corners[_far_from(corners, existing, cfg.min_distance)]
            if len(corners) > count:
                corners = corners[self._rng.choice(len(corners), count, replace=False)]
            chosen = corners
        # Too few features: random foreground pixels, min_distance apart, then merely distinct.
        for min_distance in (cfg.min_distance, 0.0):
            if len(chosen) < count:
                taken = np.concatenate([existing, chosen])
                extra = self._random_pixels(fg, count - len(chosen), taken, min_distance)
                chosen = np.concatenate([chosen, extra])
        return chosen

    def _random_pixels(
        self, mask: np.ndarray, count: int, taken: np.ndarray, min_distance: float
    ) -> np.ndarray:
        """Random distinct pixels of ``mask``, ``min_distance`` from ``taken`` and each other.

        Greedy over a seeded random order of the pixels: a pixel is kept if it is far enough
        from every pixel kept before it. The order is scanned in blocks (the result is that of
        one full scan) so that the usual case touches only a few dozen pixels.
        """
        rows, cols = np.nonzero(mask)
        cand = np.stack([cols, rows], axis=1).astype(np.float32)
        cand = cand[self._rng.permutation(len(cand))]
        min_d2 = max(min_distance, 0.5) ** 2
        picked = np.zeros((0, 2), np.float32)
        block = max(32, 8 * count)
        for start in range(0, len(cand), block):
            part = cand[start : start + block]
            part = part[_far_from(part, np.concatenate([taken, picked]), min_distance)]
            if len(part) == 0:
                continue
            far = ((part[:, None, :] - part[None, :, :]) ** 2).sum(axis=-1) >= min_d2
            alive = np.ones(len(part), bool)
            keep = []
            while len(picked) + len(keep) < count and alive.any():
                i = int(np.argmax(alive))
                keep.append(i)
                alive &= far[i]
            picked = np.concatenate([picked, part[keep]])
            if len(picked) >= count:
                break
        return picked


def _far_from(points: np.ndarray, others: np.ndarray, min_distance: float) -> np.ndarray:
    """bool [N]: which ``points`` are at least ``min_distance`` (and > 0.5 px) from ``others``."""
    if len(others) == 0:
        return np.ones(len(points), bool)
    d2 = ((points[:, None, :] - others[None, :, :]) ** 2).sum(axis=-1).min(axis=1)
    return d2 >= max(min_distance, 0.5) ** 2
