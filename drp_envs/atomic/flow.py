"""Dense optical flow between two RGB frames (Algorithm 1 line 5; Sea-RAFT in the paper)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import cv2
import numpy as np

if TYPE_CHECKING:
    from drp_envs.atomic.config import AtomicConfig

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


class FlowEstimator(Protocol):
    """Anything that maps two uint8 RGB frames [H, W, 3] to their flow float32 [H, W, 2].

    ``flow[y, x] = (dx, dy)``: the pixel at (x, y) of ``prev_rgb`` moves to
    (x + dx, y + dy) in ``next_rgb``, in pixels. Return a new array each call: the extractor
    clips it in place. An estimator may also offer ``batch(prev_rgb [N, H, W, 3], next_rgb)
    -> flow [N, H, W, 2]``; the extractor then hands it many pairs at once (a clip's forward and
    backward flows in ``drp extract``), as :class:`~drp_envs.atomic.LearnedFlow` does.
    """

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray: ...


def make_flow(config: AtomicConfig) -> FlowEstimator | None:
    """The estimator ``config.flow`` names: :class:`DISFlow` with the ``dis_*`` settings, the
    shipped :class:`~drp_envs.atomic.learned_flow.LearnedFlow`, or None for ``"simulator"``
    (the caller gives the exact flow)."""
    if config.flow == "learned":
        from drp_envs.atomic.learned_flow import LearnedFlow

        return LearnedFlow()
    if config.flow == "simulator":
        return None
    return DISFlow(config.dis_preset, config.dis_refinement, config.dis_patch_stride)


class DISFlow:
    """OpenCV's Dense Inverse Search flow on grayscale.

    Args:
        preset: ``"ultrafast"``, ``"fast"`` or ``"medium"``.
        refinement: variational refinement iterations replacing the preset's own; None keeps
            the preset's (5 for medium).
        patch_stride: patch stride replacing the preset's own (3 for medium); None keeps it.
    """

    def __init__(
        self, preset: str = "medium", refinement: int | None = None, patch_stride: int | None = None
    ) -> None:
        if preset not in _DIS_PRESETS:
            raise ValueError(f"DISFlow preset must be one of {tuple(_DIS_PRESETS)}, got {preset!r}")
        for name, value, low in (("refinement", refinement, 0), ("patch_stride", patch_stride, 1)):
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int) or value < low
            ):
                raise ValueError(f"DISFlow {name} must be an int >= {low} or None, got {value!r}")
        self.preset, self.refinement, self.patch_stride = preset, refinement, patch_stride
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
        if refinement is not None:
            self._dis.setVariationalRefinementIterations(refinement)
        if patch_stride is not None:
            self._dis.setPatchStride(patch_stride)

    def __getstate__(self) -> dict:
        # The OpenCV object does not pickle; it holds no state between calls.
        return {"preset": self.preset, "refinement": self.refinement, "stride": self.patch_stride}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["preset"], state.get("refinement"), state.get("stride"))

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        prev_gray = cv2.cvtColor(prev_rgb, cv2.COLOR_RGB2GRAY)
        next_gray = cv2.cvtColor(next_rgb, cv2.COLOR_RGB2GRAY)
        flow = self._dis.calc(prev_gray, next_gray, None)
        return np.asarray(flow, dtype=np.float32)
