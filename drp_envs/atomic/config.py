"""Configuration of the atomic-action extractor (Section 9, Algorithm 1 lines 5-8)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from drp_envs.atomic.spec import TokenSpec
from drp_envs.config_fields import (
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    PositiveUnitFloat,
    Range,
    check_fields,
)
from drp_envs.image_size import MIN_IMAGE_SIZE

TRACKERS = ("lk", "flow")
CLIP_TRACKING = ("bidirectional", "online")


@dataclass(frozen=True)
class AtomicConfig:
    """Every parameter of atomic-action extraction, validated on construction.

    Shapes: use :attr:`tokens_per_frame` (not ``num_points``) for the token axis, since the
    "Global Flow" ablation emits one token per frame.

    Attributes:
        num_points: the number of tracked keypoints, K in local mode (Table 5: 16); global
            mode tracks none and has one token per frame.
        patch_size: P, the side of each square flow patch (Table 5: 16).
        image_size: side of the square RGB frames (Table 5: 64).
        mode: ``"local"`` (K patches around tracked points, the method) or ``"global"`` (the
            paper's "Global Flow" ablation: one token per frame whose patch is the whole flow
            field resized to P x P by area interpolation, values multiplied by
            ``patch_size / image_size`` so that a displacement is measured in patch pixels,
            i.e. the patch is the flow of the downscaled video; coords (0.5, 0.5)).
        motion_window: number of consecutive tracked positions over which a point's motion is
            measured; a point is judged only once it has been tracked this many frames.
        min_motion_std: a point whose positions over the last ``motion_window`` frames have a
            standard deviation (sqrt(var x + var y), pixels) below this is dropped and resampled
            ("points with low temporal motion variance are filtered out"). 0 disables the test.
        min_motion_share: with a value above 0, a point is dropped for too little motion only if
            its spread is also below this share of the median spread of the other judged points:
            on a slow task, where everything moves little, nothing is dropped for it; a point
            that stands still while the rest of the body moves still is. 0 keeps the absolute
            test alone.
        min_distance: minimum distance in pixels between a newly sampled point and every other
            point (relaxed for the rest when the foreground is too small for K such points;
            the same rule as ``minDistance`` of ``cv2.goodFeaturesToTrack``).
        feature_quality: None (default): new points are random foreground pixels. A number in
            (0, 1]: good features are tried first, i.e. foreground pixels whose Shi-Tomasi
            corner score is at least this fraction of the best in the mask (``qualityLevel`` of
            ``cv2.goodFeaturesToTrack``; 0.01 is OpenCV's usual value); costs a corner score a
            step.
        tracker: how points move from frame to frame. ``"lk"``: pyramidal Lucas-Kanade,
            checked against the dense flow (``track_max_error``). ``"flow"``: each point moves by
            the dense flow at its position (interpolated over its foreground neighbours), with
            no second estimate; the environments' ``atomic_source="simulator"`` uses it with
            the exact flow.
        snap_distance: a point that lands off the foreground is moved onto the nearest
            foreground pixel when one lies within this many pixels, instead of being dropped
            (thin limbs at 64 x 64 are 2-3 pixels wide); 0 drops it.
        flow_on_foreground: when the foreground of both frames is given (the simulators), the
            flow is estimated on frames whose background is blanked (black outside the masks,
            dilated by one pixel), so that the scenery cannot pull the flow of the body.
        clip_tracking: how :func:`~drp_envs.atomic.extract_clip` (videos, ``drp extract``)
            chooses its points. ``"bidirectional"``: the whole clip is known, so candidates are
            tracked forward and backward through it and each slot keeps one point until it is
            truly lost (:mod:`drp_envs.atomic.clip`); ``"online"``: the step-by-step
            extractor of the environments, frame after frame.
        clip_fb_tolerance: bidirectional tracking: largest forward-backward disagreement
            (pixels, plus 10% of the motion) of a step that keeps a point.
        lk_window: side of the pyramidal Lucas-Kanade search window (odd, pixels).
        lk_levels: pyramid levels of Lucas-Kanade above the base image.
        track_max_error: largest disagreement (pixels) between a point's Lucas-Kanade
            displacement and the dense flow at its position; a point beyond it is dropped (the
            two estimates are independent, so this check costs one lookup where a
            forward-backward Lucas-Kanade pass would cost a second tracking call).
        foreground_min_flow: motion foreground (videos): smallest flow magnitude (pixels,
            after removing the median flow of the frame) that can count as moving; the
            adaptive (Otsu) threshold never goes below it.
        foreground_kernel: side of the square structuring element that cleans the motion
            foreground (opening removes specks, then closing fills holes); 1 disables it.
        dis_preset: ``"ultrafast"``, ``"fast"`` or ``"medium"``: the preset of the default
            ``cv2.DISOpticalFlow`` (medium is the most accurate and, at 64 x 64, the fastest).
        dis_refinement: variational refinement iterations of the default DIS flow, replacing
            the preset's own (5 for medium); 0 skips the refinement (a large share of the
            flow's time at 64 x 64).
        dis_patch_stride: patch stride of the default DIS flow, replacing the preset's own (3
            for medium). docs/atomic.md has the measured trade-off of these two.
        flow: the dense flow estimator. ``"dis"``: OpenCV's DIS (the ``dis_*`` fields);
            ``"learned"``: the small network trained on the simulators' exact flow, shipped
            with the package (:mod:`drp_envs.atomic.learned_flow`); ``"simulator"``: no
            estimator, the caller gives the exact flow to every step (what the environments'
            ``atomic_source="simulator"`` does). docs/atomic.md has the measurements behind
            the default.
    """

    num_points: PositiveInt = 16
    patch_size: PositiveInt = 16
    image_size: Annotated[int, Range(low=MIN_IMAGE_SIZE)] = 64
    mode: Literal["local", "global"] = "local"
    motion_window: Annotated[int, Range(low=2)] = 8
    min_motion_std: NonNegativeFloat = 0.2
    min_motion_share: NonNegativeFloat = 0.25
    min_distance: NonNegativeFloat = 3.0
    feature_quality: PositiveUnitFloat | None = None
    tracker: Literal["lk", "flow"] = "flow"
    snap_distance: NonNegativeFloat = 2.0
    flow_on_foreground: bool = True
    clip_tracking: Literal["bidirectional", "online"] = "bidirectional"
    clip_fb_tolerance: PositiveFloat = 1.0
    lk_window: Annotated[int, Range(low=3)] = 9  # odd
    lk_levels: NonNegativeInt = 1
    track_max_error: PositiveFloat = 2.0
    foreground_min_flow: NonNegativeFloat = 0.5
    foreground_kernel: PositiveInt = 3
    dis_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    dis_refinement: NonNegativeInt = 0
    dis_patch_stride: PositiveInt = 4
    flow: Literal["dis", "learned", "simulator"] = "dis"

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)
        if self.patch_size > self.image_size:
            raise ValueError(
                f"AtomicConfig.patch_size ({self.patch_size}) must not exceed image_size "
                f"({self.image_size})"
            )
        if self.lk_window % 2 == 0:
            raise ValueError(f"AtomicConfig.lk_window must be odd, got {self.lk_window}")

    @property
    def tokens_per_frame(self) -> int:
        """Length of the token axis: ``num_points`` in local mode, 1 in global mode."""
        return 1 if self.mode == "global" else self.num_points

    @property
    def spec(self) -> TokenSpec:
        """The tokens this configuration makes (keys, shapes)."""
        return TokenSpec.from_atomic(self)
