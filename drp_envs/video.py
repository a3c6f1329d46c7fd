"""Writing video clips: uint8 RGB frames to a file whose extension chooses the codec.

Writing uses ``cv2.VideoWriter`` with a codec chosen by the file extension. With
opencv-python-headless 5.1 on Linux these work (each is checked to round-trip in
tests/test_video_io.py): ``mp4v`` for ``.mp4``, VP8 for ``.webm``, ``MJPG`` for ``.avi`` and
lossless ``FFV1`` for ``.mkv`` (H.264 ``avc1`` does not: the wheel only carries a hardware
encoder). Reading is :mod:`drp_models.data.video_io`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

# Codec (FourCC) written for each extension; every one is checked to round-trip in the tests.
WRITE_CODECS = {".mp4": "mp4v", ".webm": "VP80", ".avi": "MJPG", ".mkv": "FFV1"}


def write_video(
    path: str | Path, frames: np.ndarray, fps: float = 20, codec: str | None = None
) -> Path:
    """Write RGB frames ``uint8 [T, H, W, 3]`` to a video file; the codec follows the extension.

    Args:
        path: output file; ``.mp4``, ``.webm``, ``.avi`` or ``.mkv`` (parents are created).
        frames: uint8 ``[T, H, W, 3]`` RGB, T >= 1.
        fps: frame rate stored in the container.
        codec: a FourCC overriding the per-extension default of ``WRITE_CODECS``.

    Returns:
        ``path`` as a :class:`Path`.
    """
    path = Path(path)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
        raise ValueError(f"frames must be [T, H, W, 3] with T >= 1, got shape {frames.shape}")
    if frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {frames.dtype}")
    suffix = path.suffix.lower()
    if codec is None:
        if suffix not in WRITE_CODECS:
            raise ValueError(
                f"cannot choose a codec for {path.name!r}: expected one of {sorted(WRITE_CODECS)}"
            )
        codec = WRITE_CODECS[suffix]
    if len(codec) != 4:
        raise ValueError(f"codec must be a 4-character FourCC, got {codec!r}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), float(fps), (width, height))
    try:
        if not writer.isOpened():
            raise ValueError(f"OpenCV cannot write {path.name!r} with codec {codec!r}")
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))  # RGB -> BGR
    finally:
        writer.release()
    return path
