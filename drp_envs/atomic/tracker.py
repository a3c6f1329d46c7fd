"""Keypoint tracking with resampling (Algorithm 1 line 7; CoTracker in the paper).

Each of the K slots holds one trajectory: a slot keeps its point while the point is tracked,
stays in the foreground and keeps moving, so the token index of a slot follows one local motion
over time (the DAE's inter-frame attention runs along it). A point is dropped when it is lost
(:class:`LKTracker`: Lucas-Kanade status 0, or a displacement that disagrees with the dense flow
by more than ``track_max_error``; any tracker: outside the frame), when it leaves the foreground
(unless ``snap_distance`` puts it back on a foreground pixel nearby), or when its positions over
``motion_window`` frames vary too little (absolutely, and with ``min_motion_share`` also
relative to the other points); the free slot is refilled in the same call, inside the
foreground. :class:`FlowTracker` moves points by the dense flow alone.

Sampling: random foreground pixels (a seeded draw), or with ``feature_quality`` set the good
features first (a high Shi-Tomasi corner score, the criterion of ``cv2.goodFeaturesToTrack``),
each at least ``min_distance`` from the other points, then at any distance if the foreground is
too small for that. Random pixels are the default (docs/atomic.md says why: points started on
good features lived no longer, and a flow patch of P = 16 covers a quarter of the frame, so where
in a limb its point sits matters little); the paper, too, samples its points inside the mask.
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
    ``advance(frame_t, frame_t+1, flow_t)``.
    """

    def reset(self, rng: np.random.Generator) -> None:
        """Forget every point; later sampling draws from ``rng``."""

    def select(self, frame: np.ndarray, foreground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drop invalid points, refill free slots in ``foreground`` (bool [H, W]) of ``frame``.

        Returns positions float32 [K, 2] ((x, y) pixels in ``frame``) and valid bool [K].
        """

    def advance(self, frame: np.ndarray, next_frame: np.ndarray, flow: np.ndarray) -> None:
        """Move the selected points from ``frame`` to ``next_frame``.

        ``flow`` is the dense flow ``frame -> next_frame`` (float32 [H, W, 2]), for checks.
        """


def make_tracker(config: AtomicConfig) -> PointTracker:
    """The tracker ``config.tracker`` names: :class:`LKTracker` or :class:`FlowTracker`."""
    return FlowTracker(config) if config.tracker == "flow" else LKTracker(config)


class SlotTracker:
    """K slots of foreground points with resampling; subclasses say how points move.

    Args:
        config: the extractor's configuration (K, window, thresholds).
    """

    def __init__(self, config: AtomicConfig) -> None:
        self.config = config
        k, w = config.num_points, config.motion_window
        self._foreground: np.ndarray | None = None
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
        valid = self._valid
        # Left the foreground? (Every position lies in [0, image_size - 1]: sampled pixels, and
        # Lucas-Kanade moves that leave the frame are rejected; so rounding stays in the frame.)
        ix = (self._pos + 0.5).astype(np.intp)
        off = valid & ~foreground[ix[:, 1], ix[:, 0]]
        if off.any() and self.config.snap_distance > 0:
            self._snap(np.flatnonzero(off), foreground)
            ix = (self._pos + 0.5).astype(np.intp)
        valid &= foreground[ix[:, 1], ix[:, 0]]
        self._foreground = foreground
        # Record the positions; judge the motion of points tracked a full window.
        slot = self._tick % self.config.motion_window
        self._history[slot] = self._pos
        self._age += 1
        if self.config.min_motion_std > 0:
            judged = valid & (self._age >= self.config.motion_window)
            if judged.any():
                spread = self._history.var(axis=0)
                motion_std = np.sqrt(spread[:, 0] + spread[:, 1])
                still = judged & (motion_std < self.config.min_motion_std)
                share = self.config.min_motion_share
                if share > 0 and still.any():
                    still &= motion_std < share * np.median(motion_std[judged])
                valid &= ~still
        # Refill free slots.
        self._resampled = ~valid
        free = np.flatnonzero(~valid)
        if free.size:
            gray = None
            if self.config.feature_quality is not None:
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

    def advance(self, frame: np.ndarray, next_frame: np.ndarray, flow: np.ndarray) -> None:
        raise NotImplementedError

    def _snap(self, slots: np.ndarray, foreground: np.ndarray) -> None:
        """Move the points of ``slots`` onto their nearest foreground pixel within
        ``snap_distance`` (left in place where there is none)."""
        if not foreground.any():
            return
        # Distance to, and label of, the nearest foreground pixel (the zeros of ~foreground).
        dist, labels = cv2.distanceTransformWithLabels(
            (~foreground).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        zeros = np.argwhere(foreground)  # (y, x), row-major: OpenCV's label order
        ix = (self._pos[slots] + 0.5).astype(np.intp)
        near = dist[ix[:, 1], ix[:, 0]] <= self.config.snap_distance
        target = zeros[labels[ix[:, 1], ix[:, 0]] - 1]
        moved = slots[near]
        self._pos[moved, 0] = target[near, 1]
        self._pos[moved, 1] = target[near, 0]

    def _sample(
        self, gray: np.ndarray | None, foreground: np.ndarray, count: int, existing: np.ndarray
    ) -> np.ndarray:
        """Up to ``count`` new (x, y) points in ``foreground``, away from ``existing``.

        Candidates: the foreground pixels in a seeded random order; with ``feature_quality``
        set, its good features come first (pixels whose Shi-Tomasi corner score, the smaller
        eigenvalue of the 3 x 3 structure tensor, is at least ``feature_quality`` times the best
        in the mask), each group in random order. Greedy over them: a candidate is kept if it
        is at least ``min_distance`` from ``existing`` and from every candidate kept before it;
        if that leaves too few, a second pass keeps candidates more than half a pixel from all.
        """
        cfg = self.config
        pixels = np.flatnonzero(foreground)
        if pixels.size == 0:
            return np.zeros((0, 2), np.float32)
        pixels = pixels[self._rng.permutation(pixels.size)]
        size = cfg.image_size
        px, py = pixels % size, pixels // size
        if cfg.feature_quality is not None:
            # The corner score in the mask's bounding box (with the 3 x 3 block's margin) only.
            x0, y0, w, h = cv2.boundingRect(foreground.astype(np.uint8))
            x0, y0 = max(x0 - 1, 0), max(y0 - 1, 0)
            crop = gray[y0 : y0 + h + 2, x0 : x0 + w + 2]
            score = cv2.cornerMinEigenVal(crop, 3)[py - y0, px - x0]
            good_first = np.argsort(score < cfg.feature_quality * score.max(), kind="stable")
            px, py = px[good_first], py[good_first]
        x, y = px.astype(np.float32), py.astype(np.float32)
        kept = _greedy_far(x, y, count, existing, max(cfg.min_distance, 0.5))
        if len(kept) < count:  # too small a foreground for min_distance: merely distinct
            taken = np.concatenate([existing, np.stack([x[kept], y[kept]], axis=1)])
            kept = np.concatenate([kept, _greedy_far(x, y, count - len(kept), taken, 0.5)])
        points = np.empty((len(kept), 2), np.float32)
        points[:, 0], points[:, 1] = x[kept], y[kept]
        return points


class LKTracker(SlotTracker):
    """Foreground points (random, or good features first) tracked by pyramidal Lucas-Kanade,
    checked against the dense flow, with resampling.

    Args:
        config: the extractor's configuration (K, window, thresholds).
    """

    def __init__(self, config: AtomicConfig) -> None:
        super().__init__(config)
        self._lk_params = {
            "winSize": (config.lk_window, config.lk_window),
            "maxLevel": config.lk_levels,
            "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03),
        }

    def advance(self, frame: np.ndarray, next_frame: np.ndarray, flow: np.ndarray) -> None:
        idx = np.flatnonzero(self._valid)
        if idx.size == 0:
            return
        g0 = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(next_frame, cv2.COLOR_RGB2GRAY)
        p0 = self._pos[idx]
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            g0, g1, p0.reshape(-1, 1, 2), None, **self._lk_params
        )
        p1 = p1.reshape(-1, 2)
        # Cross-check against the dense flow at the point's pixel (two independent estimates).
        half = 0.5 * (self.config.image_size - 1)
        px = (p0 + 0.5).astype(np.intp)
        error = p1 - p0
        error -= flow[px[:, 1], px[:, 0]]
        ok = error[:, 0] ** 2 + error[:, 1] ** 2 <= self.config.track_max_error**2
        ok &= status.ravel() == 1
        inside = np.abs(p1 - half) <= half  # False for NaN too
        ok &= inside[:, 0] & inside[:, 1]
        self._pos[idx] = np.where(ok[:, None], p1, p0)
        self._valid[idx] = ok


class FlowTracker(SlotTracker):
    """Foreground points moved by the dense flow at their position, with resampling.

    The displacement of a point is the bilinear interpolation of the flow over those of its
    four neighbouring pixels that are foreground (the nearest pixel when none is), so that the
    scenery's flow does not leak into a point on a thin limb. A point is lost only when it
    leaves the frame. With exact flow this is exact tracking.

    Args:
        config: the extractor's configuration (K, window, thresholds).
    """

    def advance(self, frame: np.ndarray, next_frame: np.ndarray, flow: np.ndarray) -> None:
        idx = np.flatnonzero(self._valid)
        if idx.size == 0:
            return
        s = self.config.image_size
        p0 = self._pos[idx]
        x0 = np.clip(np.floor(p0[:, 0]).astype(np.intp), 0, s - 2)
        y0 = np.clip(np.floor(p0[:, 1]).astype(np.intp), 0, s - 2)
        fx, fy = p0[:, 0] - x0, p0[:, 1] - y0
        xs = np.stack([x0, x0 + 1, x0, x0 + 1], axis=1)
        ys = np.stack([y0, y0, y0 + 1, y0 + 1], axis=1)
        weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
        if self._foreground is not None:
            on = self._foreground[ys, xs]
            masked = weights * on
            total = masked.sum(axis=1, keepdims=True)
            nearest = np.zeros_like(weights)
            nearest[np.arange(len(idx)), np.argmax(weights, axis=1)] = 1.0
            weights = np.where(total > 0, masked / np.maximum(total, 1e-12), nearest)
        step = (flow[ys, xs] * weights[..., None]).sum(axis=1)
        p1 = p0 + step
        half = 0.5 * (s - 1)
        inside = np.abs(p1 - half) <= half  # False for NaN too
        ok = inside[:, 0] & inside[:, 1]
        self._pos[idx] = np.where(ok[:, None], p1, p0).astype(np.float32)
        self._valid[idx] = ok


def _greedy_far(
    x: np.ndarray, y: np.ndarray, count: int, taken: np.ndarray, min_distance: float
) -> np.ndarray:
    """Indices of the first ``count`` candidates (x, y), in order, that are at least
    ``min_distance`` from ``taken`` [N, 2] and from each other (x and y kept apart: numpy
    reductions over a length-2 axis are slow). The candidates are scanned in blocks, with the
    result of one full scan, so that the usual case touches a few dozen of them."""
    min_d2 = min_distance**2
    kept: list[int] = []
    tx, ty = taken[:, 0], taken[:, 1]
    block = 4 * count + 16
    for start in range(0, len(x), block):
        bx, by = x[start : start + block], y[start : start + block]
        alive = np.ones(len(bx), bool)
        if len(tx):
            dx, dy = bx[:, None] - tx[None, :], by[:, None] - ty[None, :]
            alive &= (dx * dx + dy * dy).min(axis=1) >= min_d2
        dx, dy = bx[:, None] - bx[None, :], by[:, None] - by[None, :]
        far = dx * dx + dy * dy >= min_d2
        first = len(kept)
        while len(kept) < count:
            j = int(np.argmax(alive))  # the first alive candidate (0 if none is)
            if not alive[j]:
                break
            kept.append(start + j)
            alive &= far[j]
        if len(kept) == count:
            break
        tx, ty = np.concatenate([tx, x[kept[first:]]]), np.concatenate([ty, y[kept[first:]]])
    return np.asarray(kept, np.intp)
