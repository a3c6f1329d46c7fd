"""The side of the square frames: the one check every reader, renderer and config applies."""

from __future__ import annotations

from typing import Any

import numpy as np

MIN_IMAGE_SIZE = 8  # below this a 3 x 3 flow window and the DIS pyramid have nothing to read


def check_image_size(value: Any, where: str = "image_size") -> int:
    """``value`` as an int if it is a usable side of square frames (>= 8), else ValueError."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < MIN_IMAGE_SIZE:
        raise ValueError(f"{where} must be an int >= {MIN_IMAGE_SIZE}, got {value!r}")
    return int(value)
