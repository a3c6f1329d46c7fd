"""Reading and writing video clips as uint8 RGB arrays, squashed to a square frame.

Every reader returns ``uint8 [T, S, S, 3]`` RGB frames resized with ``cv2.INTER_AREA`` to
``S = image_size`` without keeping the aspect ratio ("squashed"), as IPV does for
Something-Something-V2. Decoding goes through ``cv2.VideoCapture`` (FFmpeg inside
opencv-python-headless), which reads mp4, webm, avi, mkv and mov.

Writing uses ``cv2.VideoWriter`` with a codec chosen by the file extension. With
opencv-python-headless 5.1 on Linux these are measured to work: ``mp4v`` for ``.mp4``, VP8 for
``.webm``, ``MJPG`` for ``.avi`` and lossless ``FFV1`` for ``.mkv`` (H.264 ``avc1`` does not: the
wheel only carries a hardware encoder).

Every video is written atomically (``drp_models.runtime.atomic_write.atomic_path``): readers see
the old file or the whole new one, a failed write leaves no temporary behind, and a full disk or
a folder that cannot be written is a one-line ``FileWriteError``. :func:`open_video_writer` is
the one place a ``cv2.VideoWriter`` is opened on such a temporary.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from drp_envs.image_size import check_image_size
from drp_models.runtime import atomic_write

VIDEO_EXTENSIONS = (".mp4", ".webm", ".avi", ".mkv", ".mov")
FRAME_EXTENSIONS = (".jpg", ".jpeg", ".png")
# Codec (FourCC) written for each extension; every one is checked to round-trip in the tests.
WRITE_CODECS = {".mp4": "mp4v", ".webm": "VP80", ".avi": "MJPG", ".mkv": "FFV1"}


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


def write_video(
    path: str | Path, frames: np.ndarray, fps: float = 20, codec: str | None = None
) -> Path:
    """Write RGB frames ``uint8 [T, H, W, 3]`` to a video file; the codec follows the extension.

    Args:
        path: output file; ``.mp4``, ``.webm``, ``.avi`` or ``.mkv`` (parents are created),
            written atomically.
        frames: uint8 ``[T, H, W, 3]`` RGB, T >= 1.
        fps: frame rate stored in the container.
        codec: a FourCC overriding the per-extension default of ``WRITE_CODECS``.

    Returns:
        ``path`` as a :class:`Path`.

    Raises:
        ValueError: bad frames, fps or codec.
        FileWriteError: a full disk or a folder that cannot be written (one line).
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
    height, width = frames.shape[1:3]
    with atomic_write.atomic_path(path) as tmp:
        writer = open_video_writer(tmp, codec, fps, (width, height), name=path.name)
        try:
            for frame in frames:
                writer.write(np.ascontiguousarray(frame[..., ::-1]))  # RGB -> BGR
        finally:
            writer.release()
    return path


def open_video_writer(
    tmp: str | Path, codec: str, fps: float, size: tuple[int, int], name: str | None = None
) -> cv2.VideoWriter:
    """An opened ``cv2.VideoWriter`` on ``tmp``, the temporary file of an ``atomic_path`` block.

    OpenCV reports a file it cannot create only as a writer that is not opened, so the file is
    first created through the atomic-write module's opener: a read-only folder or a full disk
    raises the file system's ``OSError`` here, which ``atomic_path`` turns into its one-line
    ``FileWriteError``. ``size`` is (width, height); ``name`` is the file named in the error of an
    unusable codec (default: ``tmp``'s name).

    Raises:
        OSError: ``tmp`` cannot be created.
        ValueError: OpenCV cannot write this container with ``codec``.
    """
    tmp = Path(tmp)
    atomic_write._open_temp(tmp, binary=True).close()  # through the module: tests inject errors
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*codec), float(fps), size)
    if not writer.isOpened():
        writer.release()
        raise ValueError(f"OpenCV cannot write {name or tmp.name!r} with codec {codec!r}")
    return writer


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
