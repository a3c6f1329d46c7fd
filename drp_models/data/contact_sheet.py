"""The contact sheet of an atomic-action cache: a few frames of every source of the corpus with
their tokens drawn, so a person sees what the model is trained on.

``drp extract`` writes ``contact_sheet.png`` beside the cache's ``meta.json`` after each shard,
drawn from every shard finished so far, so the sheet of a cache built in one call, or the one
the last of parallel shard jobs writes, shows every source. It is drawn from the cache rather
than from the videos: the frames are those the sampler serves, the tokens those the extraction
settings gave (points as dots, flow as arrows: :func:`drp_envs.atomic.draw_keypoints`).

One block per label (the source, for a ``drp videos`` corpus; unlabelled videos form one block),
showing the first video of that label by id at :data:`FRAMES_PER_SOURCE` evenly spaced steps;
at most :data:`MAX_BLOCKS` labels, the first by name.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from drp_envs.atomic import ATOMIC_KEYS, draw_keypoints
from drp_models.data.shards import SHARD_GLOB, read_cache_config, read_shard
from drp_models.runtime.atomic_write import write_bytes

CONTACT_SHEET = "contact_sheet.png"
FRAMES_PER_SOURCE = 4
SCALE = 2  # upscaling of each frame, so that the dots and arrows can be seen
MAX_BLOCKS = 256
TITLE_HEIGHT = 16  # pixels of the label line above each block's frames
GAP = 4  # white pixels between frames and between blocks
NO_LABEL = "(no label)"


def source_strips(cache_dir: str | Path, frames: int = FRAMES_PER_SOURCE, scale: int = SCALE
                  ) -> dict[str, np.ndarray]:
    """{label: uint8 [S * scale, frames * (S * scale + GAP) - GAP, 3]}: for every label of the
    finished shards of ``cache_dir``, its first video's frames at ``frames`` evenly spaced steps
    with that step's tokens drawn (step t's tokens on frame t - 1, as the tokens refer to it)."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be an int >= 1, got {frames!r}")
    cache = Path(cache_dir)
    config = read_cache_config(cache)
    flow_scale = config.image_size / config.patch_size if config.mode == "global" else 1.0
    shards = [read_shard(path) for path in sorted(cache.glob(SHARD_GLOB))]  # memory-mapped
    first: dict[str, tuple[str, int, int]] = {}  # label -> (video id, shard, video's index)
    for s, shard in enumerate(shards):
        for i, (video_id, label) in enumerate(zip(shard["ids"], shard["labels"], strict=True)):
            key = str(label) or NO_LABEL
            if key not in first or str(video_id) < first[key][0]:
                first[key] = (str(video_id), s, i)
    strips: dict[str, np.ndarray] = {}
    for label in sorted(first)[:MAX_BLOCKS]:
        _, s, i = first[label]
        shard = shards[s]
        start, length = int(shard["offsets"][i]), int(shard["lengths"][i])
        steps = np.unique(np.linspace(min(1, length - 1), length - 1, frames).round().astype(int))
        pictures = []
        for t in steps:
            tokens = {key: np.asarray(shard[key][start + t], np.float32) for key in ATOMIC_KEYS}
            frame = np.asarray(shard["pixels"][start + max(t - 1, 0)])
            pictures.append(draw_keypoints(frame, tokens, scale=scale, flow_scale=flow_scale))
        side = pictures[0].shape[0]
        strip = np.full((side, frames * (side + GAP) - GAP, 3), 255, np.uint8)
        for k, picture in enumerate(pictures):
            strip[:, k * (side + GAP): k * (side + GAP) + side] = picture
        strips[label] = strip
    return strips


def compose(strips: dict[str, np.ndarray]) -> np.ndarray:
    """The strips as titled blocks in a near-square grid: uint8 [H, W, 3] on white."""
    if not strips:
        raise ValueError("no strips to compose: the cache has no finished shard")
    height, width = next(iter(strips.values())).shape[:2]
    block_h, block_w = TITLE_HEIGHT + height + GAP, width + GAP
    cols = max(1, min(len(strips), round(math.sqrt(len(strips) * block_h / block_w))))
    rows = math.ceil(len(strips) / cols)
    sheet = np.full((rows * block_h + GAP, cols * block_w + GAP, 3), 255, np.uint8)
    for n, (label, strip) in enumerate(strips.items()):
        r, c = divmod(n, cols)
        y, x = GAP + r * block_h, GAP + c * block_w
        cv2.putText(sheet, label, (x, y + TITLE_HEIGHT - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        sheet[y + TITLE_HEIGHT: y + TITLE_HEIGHT + height, x: x + width] = strip
    return sheet


def write_contact_sheet(cache_dir: str | Path) -> Path | None:
    """Draw ``contact_sheet.png`` beside the cache's ``meta.json`` (atomically); ``None`` when
    the cache has no finished shard yet."""
    strips = source_strips(cache_dir)
    if not strips:
        return None
    ok, png = cv2.imencode(".png", cv2.cvtColor(compose(strips), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("OpenCV could not encode the contact sheet as PNG")
    return write_bytes(Path(cache_dir) / CONTACT_SHEET, png.tobytes())
