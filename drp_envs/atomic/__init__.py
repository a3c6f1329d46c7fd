"""Atomic actions: optical-flow patches cropped around tracked keypoints (numpy + OpenCV only).

The one extractor used by the environments (step by step) and by the video pipeline (whole
clips)::

    from drp_envs.atomic import AtomicActionExtractor, AtomicConfig, extract_clip
    ext = AtomicActionExtractor(AtomicConfig(num_points=16, patch_size=16, image_size=64))
    tokens = ext.reset(frame, foreground=mask_or_None, seed=episode_seed)
    tokens = ext.step(frame, foreground=mask_or_None)
    clip = extract_clip(frames, foreground=None, config=ext.config, seed=0)  # leading T axis
    ext.config.spec  # TokenSpec: the keys and shapes of the tokens (spec.py)
    # (videos: points tracked forward and backward through the whole clip, see clip.py)
    AtomicConfig(flow="learned")  # the flow estimator: "dis", "learned" or "simulator"
"""

from drp_envs.atomic.clip import ClipTracks, track_clip
from drp_envs.atomic.config import AtomicConfig
from drp_envs.atomic.draw import draw_clip, draw_keypoints
from drp_envs.atomic.extractor import (
    AtomicActionExtractor,
    blank_background,
    check_foreground,
    check_frame,
    clip_tracks,
    empty_tokens,
    extract_clip,
    tokens_from_tracks,
)
from drp_envs.atomic.flow import DISFlow, FlowEstimator, make_flow
from drp_envs.atomic.foreground import Foreground, MotionForeground
from drp_envs.atomic.learned_flow import LearnedFlow
from drp_envs.atomic.spec import ATOMIC_KEYS, FRAME_KEYS, TokenSpec
from drp_envs.atomic.tracker import FlowTracker, LKTracker, PointTracker, make_tracker

__all__ = [
    "ATOMIC_KEYS",
    "FRAME_KEYS",
    "AtomicActionExtractor",
    "AtomicConfig",
    "ClipTracks",
    "DISFlow",
    "FlowEstimator",
    "FlowTracker",
    "Foreground",
    "LKTracker",
    "LearnedFlow",
    "MotionForeground",
    "PointTracker",
    "TokenSpec",
    "blank_background",
    "check_foreground",
    "check_frame",
    "clip_tracks",
    "draw_clip",
    "draw_keypoints",
    "empty_tokens",
    "extract_clip",
    "make_flow",
    "make_tracker",
    "tokens_from_tracks",
    "track_clip",
]
