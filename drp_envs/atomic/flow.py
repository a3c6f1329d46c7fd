"""Dense optical flow between two RGB frames (Algorithm 1 line 5; Sea-RAFT in the paper)."""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


class FlowEstimator(Protocol):
    """Anything that maps two uint8 RGB frames [H, W, 3] to their flow float32 [H, W, 2].

    ``flow[y, x] = (dx, dy)``: the pixel at (x, y) of ``prev_rgb`` moves to
    (x + dx, y + dy) in ``next_rgb``, in pixels. Return a new array each call: the extractor
    clips it in place.
    """

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray: ...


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
