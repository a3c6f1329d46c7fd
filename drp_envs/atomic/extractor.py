"""Atomic actions from frames: flow patches around tracked keypoints (Algorithm 1 lines 5-8).

One extractor serves the live environments (:meth:`AtomicActionExtractor.reset` /
:meth:`AtomicActionExtractor.step`) and the offline video pipeline (:func:`extract_clip`, the
same loop over a clip), so a patch from a video and one from an environment are made alike.

The tokens of step t describe the motion o_{t-1} -> o_t (the contract of
:mod:`drp_envs.atomic.spec`):

- ``atomic_flow`` float32 [K, P, P, 2]: the flow (dx, dy) in pixels, clipped to
  [-image_size, image_size], in the P x P window centred on each point's position in o_{t-1}
  rounded to the nearest pixel (the point is at row/column P // 2 of its patch); outside the
  frame the window reads zero.
- ``atomic_coords`` float32 [K, 2]: (x, y) of each point in o_{t-1}, divided by
  ``image_size - 1`` so that pixel centres 0 .. image_size - 1 map to [0, 1].
- ``atomic_mask`` float32 [K]: 1 for a valid point, 0 for an empty slot; empty slots have zero
  flow and coords.

K is ``config.tokens_per_frame``. At reset there is no previous frame: every array is zero.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from drp_envs.atomic.clip import ClipTracks, track_clip
from drp_envs.atomic.config import AtomicConfig
from drp_envs.atomic.flow import FlowEstimator, make_flow
from drp_envs.atomic.foreground import Foreground, MotionForeground
from drp_envs.atomic.spec import ATOMIC_KEYS
from drp_envs.atomic.tracker import PointTracker, make_tracker


def empty_tokens(
    config: AtomicConfig | None = None, num_steps: int | None = None
) -> dict[str, np.ndarray]:
    """All-zero tokens (the reset entry); with ``num_steps`` a leading time axis of that length."""
    spec = (config or AtomicConfig()).spec
    return spec.empty(() if num_steps is None else (num_steps,))


def check_frame(frame: np.ndarray, image_size: int) -> np.ndarray:
    """Return ``frame`` if it is uint8 [image_size, image_size, 3], else raise ValueError."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        kind = getattr(frame, "dtype", type(frame).__name__)
        raise ValueError(f"frame must be a uint8 numpy array, got {kind}")
    if frame.shape != (image_size, image_size, 3):
        raise ValueError(
            f"frame must have shape ({image_size}, {image_size}, 3), got {frame.shape}"
        )
    return frame


def check_foreground(mask: np.ndarray | None, image_size: int) -> np.ndarray | None:
    """Return ``mask`` as bool [image_size, image_size] (None stays None), else ValueError."""
    if mask is None:
        return None
    if not isinstance(mask, np.ndarray) or mask.dtype not in (np.bool_, np.uint8):
        kind = getattr(mask, "dtype", type(mask).__name__)
        raise ValueError(f"foreground must be a bool or uint8 numpy array or None, got {kind}")
    if mask.shape != (image_size, image_size):
        raise ValueError(
            f"foreground must have shape ({image_size}, {image_size}), got {mask.shape}"
        )
    return mask if mask.dtype == np.bool_ else mask != 0


def blank_background(frame: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``frame`` black outside ``mask`` dilated by one pixel (a new array): what the flow sees
    with ``flow_on_foreground``, so that the scenery cannot pull the flow of the body."""
    keep = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return np.where(keep[..., None], frame, np.uint8(0))


class AtomicActionExtractor:
    """Turns a stream of frames into atomic-action tokens, one step at a time.

    Args:
        config: extraction parameters (defaults: K=16, P=16, 64 x 64).
        flow: dense flow model (default: the one ``config.flow`` names; with
            ``flow="simulator"`` none, and every :meth:`step` must be given the flow).
        foreground: model for frames given without a mask (default :class:`MotionForeground`).
        tracker: point tracker (default: the one ``config.tracker`` names); unused in global
            mode.
        opencv_threads: if not None, ``cv2.setNumThreads(opencv_threads)`` (process-wide). The
            default 1: on 64 x 64 frames OpenCV's thread pool only adds hand-off cost, and RL
            runs parallelize over environments instead.

    Example::

        ext = AtomicActionExtractor(AtomicConfig())
        tokens = ext.reset(frame0, foreground=mask0, seed=0)   # all zero
        tokens = ext.step(frame1, foreground=mask1)            # motion frame0 -> frame1
    """

    def __init__(
        self,
        config: AtomicConfig | None = None,
        *,
        flow: FlowEstimator | None = None,
        foreground: Foreground | None = None,
        tracker: PointTracker | None = None,
        opencv_threads: int | None = 1,
    ) -> None:
        if opencv_threads is not None:
            cv2.setNumThreads(opencv_threads)
        self.config = cfg = config or AtomicConfig()
        if not isinstance(cfg, AtomicConfig):
            raise ValueError(f"config must be an AtomicConfig, got {type(cfg).__name__}")
        self.flow = flow or make_flow(cfg)
        self.foreground = foreground or MotionForeground(
            cfg.foreground_min_flow, cfg.foreground_kernel
        )
        self.tracker = tracker or make_tracker(cfg)
        s, p = cfg.image_size, cfg.patch_size
        self._before = p // 2  # rows/columns of the window before its centre
        self._padded = np.zeros((s + p - 1, s + p - 1, 2), np.float32)
        # windows[y, x] is the P x P window (as [2, P, P]) of the padded flow centred on (x, y).
        self._windows = sliding_window_view(self._padded, (p, p), axis=(0, 1))
        self._prev_frame: np.ndarray | None = None
        self._prev_foreground: np.ndarray | None = None
        self.last_flow: np.ndarray | None = None
        """float32 [H, W, 2]: the dense flow of the last step (None after reset)."""

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_windows"]  # a view of _padded: a pickled copy would stop seeing new flow
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        p = self.config.patch_size
        self._windows = sliding_window_view(self._padded, (p, p), axis=(0, 1))

    def reset(
        self, frame: np.ndarray, foreground: np.ndarray | None = None, seed: int | None = None
    ) -> dict[str, np.ndarray]:
        """Start a sequence at ``frame``; sampling draws from a Generator seeded by ``seed``.

        Returns the all-zero tokens (no previous frame).
        """
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
            raise ValueError(f"seed must be an int or None, got {seed!r}")
        s = self.config.image_size
        self._prev_frame = check_frame(frame, s).copy()
        fg = check_foreground(foreground, s)
        self._prev_foreground = None if fg is None else fg.copy()
        self.tracker.reset(np.random.default_rng(seed))
        self.last_flow = None
        return empty_tokens(self.config)

    def step(
        self,
        frame: np.ndarray,
        foreground: np.ndarray | None = None,
        flow: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Tokens of the motion from the previous frame to ``frame``.

        ``foreground`` is the mask of ``frame`` (bool/uint8 [H, W]); it is used at the next step,
        when ``frame`` is the previous frame. None: computed from the flow by the foreground model.
        ``flow``: the flow previous frame -> ``frame`` (float32 [H, W, 2]) when it is known, e.g.
        the simulator's exact flow; None: estimated by the flow model.
        """
        if self._prev_frame is None:
            raise RuntimeError("call reset() before step()")
        cfg = self.config
        s = cfg.image_size
        frame = check_frame(frame, s)
        fg_next = check_foreground(foreground, s)
        prev = self._prev_frame
        given = flow is not None
        if not given:
            flow = self.estimate_flow(prev, frame, self._prev_foreground, fg_next)
        if not isinstance(flow, np.ndarray) or flow.shape != (s, s, 2):
            source = "the given flow" if given else f"flow estimator {type(self.flow).__name__}"
            raise ValueError(
                f"{source} must be [{s}, {s}, 2], "
                f"got {getattr(flow, 'shape', type(flow).__name__)}"
            )
        flow = flow.astype(np.float32) if given or flow.dtype != np.float32 else flow
        np.minimum(flow, s, out=flow)  # clip to [-s, s] in place (np.clip's wrapper is slow)
        np.maximum(flow, -s, out=flow)
        self.last_flow = flow
        if cfg.mode == "global":
            tokens = self._global_tokens(flow)
        else:
            fg = self._prev_foreground
            if fg is None:
                fg = self.foreground(prev, frame, flow)
            positions, valid = self.tracker.select(prev, fg)
            tokens = self._local_tokens(flow, positions, valid)
            self.tracker.advance(prev, frame, flow)
        self._prev_frame = frame.copy()
        self._prev_foreground = None if fg_next is None else fg_next.copy()
        return tokens

    def estimate_flow(
        self,
        prev: np.ndarray,
        frame: np.ndarray,
        prev_fg: np.ndarray | None = None,
        next_fg: np.ndarray | None = None,
    ) -> np.ndarray:
        """The flow model's flow ``prev -> frame``; with ``flow_on_foreground`` and both masks
        given, on the frames blanked outside their (dilated) masks."""
        pair = [None if m is None else m[None] for m in (prev_fg, next_fg)]
        return self.estimate_flows(prev[None], frame[None], *pair)[0]

    def estimate_flows(
        self,
        prevs: np.ndarray,
        frames: np.ndarray,
        prev_fgs: np.ndarray | None = None,
        next_fgs: np.ndarray | None = None,
    ) -> np.ndarray:
        """:meth:`estimate_flow` of N pairs (uint8 [N, H, W, 3], masks [N, H, W] or None):
        float32 [N, H, W, 2]. A flow model with a ``batch`` method (the learned flow) gets the
        N pairs in one call."""
        if self.flow is None:
            raise ValueError(
                "AtomicConfig.flow is 'simulator': there is no estimator, so the exact flow "
                "must be given to step() (an environment's atomic_source='simulator' does it; "
                "videos need flow='dis' or 'learned')"
            )
        n, s = len(prevs), self.config.image_size
        if n == 0:
            return np.zeros((0, s, s, 2), np.float32)
        if self.config.flow_on_foreground and prev_fgs is not None and next_fgs is not None:
            prevs = np.stack([blank_background(a, m) for a, m in zip(prevs, prev_fgs, strict=True)])
            frames = np.stack(
                [blank_background(b, m) for b, m in zip(frames, next_fgs, strict=True)]
            )
        if hasattr(self.flow, "batch"):
            return self.flow.batch(prevs, frames)
        return np.stack([self.flow(a, b) for a, b in zip(prevs, frames, strict=True)])

    def _local_tokens(
        self, flow: np.ndarray, positions: np.ndarray, valid: np.ndarray
    ) -> dict[str, np.ndarray]:
        cfg = self.config
        s = cfg.image_size
        b = self._before
        self._padded[b : b + s, b : b + s] = flow
        # A tracker keeps its points inside the frame; clip anyway (a custom one may not).
        positions = np.minimum(np.maximum(positions, 0), s - 1, dtype=np.float32)
        centre = (positions + 0.5).astype(np.intp)
        keep = valid.astype(np.float32)
        windows = self._windows[centre[:, 1], centre[:, 0]].transpose(0, 2, 3, 1)
        patches = np.empty((len(keep), cfg.patch_size, cfg.patch_size, 2), np.float32)
        np.multiply(windows, keep[:, None, None, None], out=patches)
        coords = positions * np.float32(1.0 / (s - 1))
        coords *= keep[:, None]
        return {"atomic_flow": patches, "atomic_coords": coords, "atomic_mask": keep}

    def _global_tokens(self, flow: np.ndarray) -> dict[str, np.ndarray]:
        p, s = self.config.patch_size, self.config.image_size
        small = cv2.resize(flow, (p, p), interpolation=cv2.INTER_AREA) * np.float32(p / s)
        return {
            "atomic_flow": small.reshape(1, p, p, 2).astype(np.float32, copy=False),
            "atomic_coords": np.full((1, 2), 0.5, np.float32),
            "atomic_mask": np.ones(1, np.float32),
        }


def clip_tracks(
    frames: np.ndarray,
    foreground: np.ndarray | None,
    extractor: AtomicActionExtractor,
    seed: int | None = 0,
) -> tuple[ClipTracks, np.ndarray]:
    """Bidirectional tracks of a clip and its forward flows float32 [T-1, S, S, 2].

    ``foreground``: bool [T, S, S], or None for the extractor's motion foreground (frame t from
    the flow t -> t+1, the last frame from the flow back to the one before).
    """
    s = extractor.config.image_size
    frames = np.stack([check_frame(f, s) for f in frames])
    if foreground is None:
        firsts = seconds = None
    else:
        masks = np.stack([check_foreground(m, s) for m in foreground])
        firsts = np.concatenate([masks[:-1], masks[1:]])
        seconds = np.concatenate([masks[1:], masks[:-1]])
    # Forward t -> t+1 and backward t+1 -> t, all in one call to the flow model.
    both = extractor.estimate_flows(
        np.concatenate([frames[:-1], frames[1:]]),
        np.concatenate([frames[1:], frames[:-1]]),
        firsts,
        seconds,
    )
    both = np.asarray(both, np.float32)
    if both.shape != (2 * (len(frames) - 1), s, s, 2):
        raise ValueError(
            f"flow estimator {type(extractor.flow).__name__} must return "
            f"[{s}, {s}, 2] flows, got {both.shape[1:]}"
        )
    np.clip(both, -s, s, out=both)
    fwd, bwd = both[: len(frames) - 1], both[len(frames) - 1 :]
    if foreground is None:
        fg = [extractor.foreground(frames[t], frames[t + 1], fwd[t]) for t in range(len(fwd))]
        last = len(frames) - 1
        fg.append(
            extractor.foreground(frames[last], frames[last - 1], bwd[-1])
            if len(fwd)
            else np.zeros((s, s), bool)
        )
        fg = np.stack(fg)
    else:
        fg = masks
    return track_clip(fwd, bwd, fg, extractor.config, seed), fwd


def tokens_from_tracks(
    tracks: ClipTracks, forward: np.ndarray, extractor: AtomicActionExtractor
) -> dict[str, np.ndarray]:
    """Tokens [T, ...] of a clip from its tracks and forward flows (entry 0 all zero)."""
    out = empty_tokens(extractor.config, len(tracks.valid))
    for t in range(1, len(tracks.valid)):
        tokens = extractor._local_tokens(
            forward[t - 1], tracks.positions[t - 1], tracks.valid[t - 1]
        )
        for key in ATOMIC_KEYS:
            out[key][t] = tokens[key]
    return out


def extract_clip(
    frames: np.ndarray,
    foreground: np.ndarray | None = None,
    config: AtomicConfig | None = None,
    seed: int | None = 0,
    *,
    extractor: AtomicActionExtractor | None = None,
) -> dict[str, np.ndarray]:
    """Tokens of a whole clip.

    With ``config.clip_tracking == "bidirectional"`` (the default; local mode) the points are
    tracked through the whole clip, forward and backward (:mod:`drp_envs.atomic.clip`); with
    ``"online"`` (and in global mode) the result is exactly
    :meth:`~AtomicActionExtractor.reset` then ``step``s. Either way entry t holds the flow
    patches of o_{t-1} -> o_t around the points' positions in o_{t-1}.

    Args:
        frames: uint8 [T, H, W, 3], T >= 1, H = W = image_size.
        foreground: None (motion foreground) or bool/uint8 [T, H, W].
        config: extraction parameters (ignored when ``extractor`` is given).
        seed: seeds the point sampling.
        extractor: reuse this extractor (and its models) instead of building one.

    Returns:
        dict of ``ATOMIC_KEYS`` with a leading T axis; entry 0 is the all-zero reset entry.
    """
    ext = extractor or AtomicActionExtractor(config)
    s = ext.config.image_size
    if not isinstance(frames, np.ndarray) or frames.ndim != 4 or len(frames) == 0:
        raise ValueError(
            f"frames must be a uint8 array [T, {s}, {s}, 3] with T >= 1, "
            f"got {getattr(frames, 'shape', type(frames).__name__)}"
        )
    if foreground is not None and (
        not isinstance(foreground, np.ndarray) or foreground.shape != frames.shape[:3]
    ):
        raise ValueError(
            f"foreground must be None or [T, H, W] = {frames.shape[:3]}, "
            f"got {getattr(foreground, 'shape', type(foreground).__name__)}"
        )
    out = empty_tokens(ext.config, len(frames))
    if ext.config.clip_tracking == "bidirectional" and ext.config.mode == "local":
        if len(frames) < 2:
            return out
        tracks, forward = clip_tracks(frames, foreground, ext, seed)
        return tokens_from_tracks(tracks, forward, ext)
    masks = [None] * len(frames) if foreground is None else foreground
    ext.reset(frames[0], foreground=masks[0], seed=seed)
    for t in range(1, len(frames)):
        tokens = ext.step(frames[t], foreground=masks[t])
        for key in ATOMIC_KEYS:
            out[key][t] = tokens[key]
    return out
