"""Foreground masks: where the agent and the objects it moves are (Algorithm 1 line 6).

The paper segments the first frame with Grounded SAM. Simulators pass their renderer's
segmentation instead; for videos, :class:`MotionForeground` marks the pixels that move.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np


class Foreground(Protocol):
    """Anything that gives the foreground of ``prev_rgb`` as bool [H, W].

    It sees both frames and their flow ``prev_rgb -> next_rgb`` (float32 [H, W, 2]).
    """

    def __call__(
        self, prev_rgb: np.ndarray, next_rgb: np.ndarray, flow: np.ndarray
    ) -> np.ndarray: ...


class MotionForeground:
    """Motion mask: pixels whose flow differs from the frame's median flow.

    The median flow is subtracted first (a panning camera moves the whole frame), then the
    residual magnitude is thresholded by Otsu's method, never below ``min_flow``, and the
    mask is cleaned by a morphological opening (removes specks) then closing (fills holes).

    Args:
        min_flow: smallest residual flow magnitude (pixels) that can count as moving.
        kernel: side of the square structuring element; 1 disables the cleaning.
    """

    def __init__(self, min_flow: float = 0.5, kernel: int = 3) -> None:
        if min_flow < 0:
            raise ValueError(f"MotionForeground min_flow must be >= 0, got {min_flow}")
        if kernel < 1:
            raise ValueError(f"MotionForeground kernel must be >= 1, got {kernel}")
        self.min_flow = float(min_flow)
        self._kernel = np.ones((kernel, kernel), np.uint8) if kernel > 1 else None

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray, flow: np.ndarray) -> np.ndarray:
        residual = flow - np.median(flow.reshape(-1, 2), axis=0)
        magnitude = np.sqrt(residual[..., 0] ** 2 + residual[..., 1] ** 2)
        peak = float(magnitude.max())
        if peak <= self.min_flow:
            return np.zeros(magnitude.shape, dtype=bool)
        scaled = (magnitude * (255.0 / peak)).astype(np.uint8)
        otsu, _ = cv2.threshold(scaled, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        threshold = max(self.min_flow, otsu * peak / 255.0)
        mask = (magnitude > threshold).astype(np.uint8)
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._kernel)
        return mask.astype(bool)
