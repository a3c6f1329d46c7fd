"""Reading video clips as uint8 RGB arrays, squashed to a square frame.

Every reader returns ``uint8 [T, S, S, 3]`` RGB frames resized with ``cv2.INTER_AREA`` to
``S = image_size`` without keeping the aspect ratio ("squashed"), as IPV does for
Something-Something-V2. Decoding goes through ``cv2.VideoCapture`` (FFmpeg inside
opencv-python-headless), which reads mp4, webm, avi, mkv and mov.

Writing is :func:`drp_envs.video.write_video` (the simulator corpus writes videos too).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from drp_envs.image_size import check_image_size

VIDEO_EXTENSIONS = (".mp4", ".webm", ".avi", ".mkv", ".mov")
FRAME_EXTENSIONS = (".jpg", ".jpeg", ".png")


class VideoReadError(ValueError):
    """A video file or frame folder is missing, cannot be decoded, or holds no frames."""


def squash(frame: np.ndarray, image_size: int) -> np.ndarray:
    """Resize one ``[H, W, 3]`` frame to ``[image_size, image_size, 3]``, ignoring aspect ratio."""
    if frame.shape[0] == image_size and frame.shape[1] == image_size:
        return frame
    return cv2.resize(frame, (image_size, image_size), interpolation=cv2.INTER_AREA)


def read_video(path: str | Path, image_size: int = 64, max_frames: int | None = None) -> np.ndarray:
    """Decode a video file into RGB frames squashed to ``image_size``.

    Args:
        path: an mp4/webm/avi/mkv/mov file.
        image_size: side of the square output frames.
        max_frames: stop after this many frames (``None``: the whole video).

    Returns:
        uint8 ``[T, image_size, image_size, 3]`` RGB.

    Raises:
        VideoReadError: the file is missing, cannot be opened or decodes to no frames.
    """
    check_image_size(image_size)
    path = Path(path)
    if not path.is_file():
        raise VideoReadError(f"video file not found: {path}")
    if path.stat().st_size == 0:
        raise VideoReadError(f"video file is empty (0 bytes): {path}")
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise VideoReadError(f"cannot open video (unknown container or corrupt): {path}")
        frames = []
        while max_frames is None or len(frames) < max_frames:
            try:
                ok, frame = capture.read()
            except cv2.error as err:  # a broken stream can raise inside the decoder
                raise VideoReadError(f"decoding failed in {path}: {err}") from err
            if not ok or frame is None:
                break
            if frame.ndim == 2:
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
            frames.append(squash(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), image_size))
    finally:
        capture.release()
    if not frames:
        raise VideoReadError(f"no frames could be decoded from {path}")
    return np.stack(frames).astype(np.uint8, copy=False)


def frame_files(directory: str | Path) -> list[Path]:
    """The image files of a frame folder (``000001.jpg``, ...), in name order."""
    directory = Path(directory)
    return sorted(p for p in directory.iterdir() if p.suffix.lower() in FRAME_EXTENSIONS)


def read_frames_dir(
    directory: str | Path, num_frames: int | None = None, image_size: int = 64
) -> np.ndarray:
    """Read a folder of extracted frames (``<id>/000001.jpg, 000002.jpg, ...``).

    Args:
        directory: the folder of one video.
        num_frames: read only the first ``num_frames`` frames (``None``: all).
        image_size: side of the square output frames.

    Returns:
        uint8 ``[T, image_size, image_size, 3]`` RGB.

    Raises:
        VideoReadError: the folder is missing, holds no images, or an image cannot be decoded.
    """
    check_image_size(image_size)
    directory = Path(directory)
    if not directory.is_dir():
        raise VideoReadError(f"frame folder not found: {directory}")
    files = frame_files(directory)
    if num_frames is not None:
        files = files[:num_frames]
    if not files:
        raise VideoReadError(f"no {'/'.join(FRAME_EXTENSIONS)} frames in {directory}")
    frames = []
    for file in files:
        image = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if image is None:
            raise VideoReadError(f"cannot decode frame {file}")
        frames.append(squash(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), image_size))
    return np.stack(frames)
