"""The contact sheet `drp extract` draws beside the cache: every source, with its tokens."""

import cv2
import numpy as np
import pytest

from drp_envs.atomic import AtomicConfig
from drp_envs.sim_corpus import source_by_name
from drp_models.data.contact_sheet import (
    CONTACT_SHEET,
    GAP,
    TITLE_HEIGHT,
    compose,
    source_strips,
    write_contact_sheet,
)
from drp_models.data.extract import extract_corpus
from drp_models.data.shards import read_shard
from drp_models.data.sim_videos import render_corpus

SOURCES = ("dmc-cartpole-swingup", "dmc-finger-spin", "mw-window-open")
CONFIG = AtomicConfig(num_points=4, patch_size=8, image_size=32)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("sheet")
    render_corpus(root / "videos", videos_per_source=2, frames=10, image_size=32,
                  sources=[source_by_name(n) for n in SOURCES], progress=False)
    out = root / "cache"
    for shard in range(2):
        extract_corpus(root / "videos", out, shard=shard, num_shards=2, config=CONFIG,
                       min_frames=2, progress=False)
    return out


def test_extract_writes_a_sheet_of_every_source(cache):
    image = cv2.imread(str(cache / CONTACT_SHEET))
    assert image is not None and image.ndim == 3
    strips = source_strips(cache)
    assert list(strips) == sorted(SOURCES)  # both shards' videos, one block per source
    np.testing.assert_array_equal(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), compose(strips))
    side = CONFIG.image_size * 2
    for strip in strips.values():
        assert strip.shape == (side, 4 * (side + GAP) - GAP, 3)


def test_the_strips_show_the_tokens_on_the_cached_frames(cache):
    strips = source_strips(cache, frames=2, scale=1)
    shards = [read_shard(p) for p in sorted(cache.glob("shard-*.npz"))]
    shard = next(s for s in shards if "dmc-finger-spin-0" in list(s["ids"]))
    i = list(shard["ids"]).index("dmc-finger-spin-0")
    start, length = int(shard["offsets"][i]), int(shard["lengths"][i])
    last = shard["pixels"][start + length - 2]  # the frame the last step's tokens refer to
    drawn = strips["dmc-finger-spin"][:, -CONFIG.image_size:]
    assert shard["atomic_mask"][start + length - 1].any()
    differs = np.any(drawn != last, axis=-1)
    assert 0 < differs.mean() < 0.5  # the frame itself, with dots and arrows drawn on it


def test_compose_lays_out_titled_blocks_and_refuses_nothing():
    strips = {f"s{i}": np.zeros((8, 20, 3), np.uint8) for i in range(5)}
    sheet = compose(strips)
    block_h, block_w = TITLE_HEIGHT + 8 + GAP, 20 + GAP
    assert (sheet.shape[0] - GAP) % block_h == 0 and (sheet.shape[1] - GAP) % block_w == 0
    blocks = ((sheet.shape[0] - GAP) // block_h) * ((sheet.shape[1] - GAP) // block_w)
    assert 5 <= blocks < 10 and (sheet == 0).sum() >= 5 * 8 * 20 * 3
    with pytest.raises(ValueError, match="no strips"):
        compose({})


def test_a_cache_without_shards_has_no_sheet(tmp_path, cache):
    (tmp_path / "meta.json").write_bytes((cache / "meta.json").read_bytes())
    assert write_contact_sheet(tmp_path) is None and not (tmp_path / CONTACT_SHEET).exists()
    with pytest.raises(ValueError, match="frames"):
        source_strips(cache, frames=0)
