"""Pictures of atomic actions for videos a person can watch: points as dots, flow as arrows."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np


def _palette(count: int) -> list[tuple[int, int, int]]:
    """``count`` distinct RGB colours; slot k always gets colour k, so tracks can be followed."""
    return [
        tuple(int(255 * c) for c in colorsys.hsv_to_rgb(k / max(count, 1), 0.9, 1.0))
        for k in range(count)
    ]


def draw_keypoints(
    frame: np.ndarray,
    tokens: dict[str, np.ndarray],
    scale: int = 4,
    flow_scale: float = 1.0,
) -> np.ndarray:
    """Upscale ``frame`` and draw each valid point as a dot and its flow as an arrow.

    Args:
        frame: uint8 RGB [H, W, 3], the frame the tokens' coords refer to (o_{t-1}).
        tokens: one step's tokens (``atomic_flow`` [K, P, P, 2], ``atomic_coords`` [K, 2],
            ``atomic_mask`` [K]).
        scale: integer upscaling factor of the picture.
        flow_scale: arrow length per flow pixel, in frame pixels (the arrow shows the flow at
            the patch centre, i.e. the point's own motion). For global-mode tokens pass
            ``image_size / patch_size`` to undo their scaling.

    Returns:
        uint8 RGB [H * scale, W * scale, 3].
    """
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3:
        raise ValueError(f"frame must be uint8 [H, W, 3], got {getattr(frame, 'shape', frame)}")
    if isinstance(scale, bool) or not isinstance(scale, int) or scale < 1:
        raise ValueError(f"scale must be an int >= 1, got {scale!r}")
    h, w = frame.shape[:2]
    image = cv2.resize(frame, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    flow, coords, mask = tokens["atomic_flow"], tokens["atomic_coords"], tokens["atomic_mask"]
    p = flow.shape[1]
    colours = _palette(len(mask))
    radius = max(1, scale // 2)
    for k in np.flatnonzero(mask > 0):
        x = (coords[k, 0] * (w - 1) + 0.5) * scale
        y = (coords[k, 1] * (h - 1) + 0.5) * scale
        dx, dy = flow[k, p // 2, p // 2] * flow_scale * scale
        start = (int(round(x)), int(round(y)))
        end = (int(round(x + dx)), int(round(y + dy)))
        if start != end:
            cv2.arrowedLine(image, start, end, colours[k], 1, cv2.LINE_AA, tipLength=0.3)
        cv2.circle(image, start, radius, colours[k], -1, cv2.LINE_AA)
    return image


def draw_clip(
    frames: np.ndarray,
    tokens: dict[str, np.ndarray],
    scale: int = 4,
    flow_scale: float = 1.0,
) -> np.ndarray:
    """Pictures of a clip's tokens: uint8 [T, H * scale, W * scale, 3].

    The tokens of step t refer to frame t - 1, so picture t shows frame t - 1 with the motion
    into frame t; picture 0 shows frame 0 alone (its tokens are the all-zero reset entry).
    """
    if not isinstance(frames, np.ndarray) or frames.ndim != 4 or len(frames) == 0:
        shape = getattr(frames, "shape", type(frames).__name__)
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {shape}")
    pictures = []
    for t in range(len(frames)):
        step = {key: value[t] for key, value in tokens.items()}
        pictures.append(draw_keypoints(frames[max(t - 1, 0)], step, scale, flow_scale))
    return np.stack(pictures)
