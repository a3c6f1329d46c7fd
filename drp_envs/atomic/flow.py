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
    (x + dx, y + dy) in ``next_rgb``, in pixels.
    """

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray: ...


class DISFlow:
    """OpenCV's Dense Inverse Search flow on grayscale (~0.4 ms a pair at 64 x 64, one core).

    Args:
        preset: ``"ultrafast"``, ``"fast"`` or ``"medium"``.
    """

    def __init__(self, preset: str = "medium") -> None:
        if preset not in _DIS_PRESETS:
            raise ValueError(f"DISFlow preset must be one of {tuple(_DIS_PRESETS)}, got {preset!r}")
        self.preset = preset
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])

    def __getstate__(self) -> dict:
        return {"preset": self.preset}  # the OpenCV object does not pickle; it holds no state

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["preset"])

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        prev_gray = cv2.cvtColor(prev_rgb, cv2.COLOR_RGB2GRAY)
        next_gray = cv2.cvtColor(next_rgb, cv2.COLOR_RGB2GRAY)
        flow = self._dis.calc(prev_gray, next_gray, None)
        return np.asarray(flow, dtype=np.float32)
