"""The held-out split (split.json): whole bodies and episodes held out, written by `drp videos`,
carried into the cache by `drp extract`, read back by drp_models.data.split."""

import json

import pytest

from drp_envs.atomic import AtomicConfig
from drp_envs.sim_corpus import DEFAULT_SOURCES, policy_of, source_by_name
from drp_models.data.extract import extract_corpus
from drp_models.data.sim_videos import DEFAULT_VIDEOS_PER_SOURCE, render_corpus
from drp_models.data.split import (
    HELD_OUT_BODIES,
    SPLIT_FILE,
    Clip,
    carry_split,
    make_split,
    read_split,
    write_split,
)


def _default_clips(per_source: int = DEFAULT_VIDEOS_PER_SOURCE) -> dict[str, Clip]:
    return {
        f"{s.name}-{n}": Clip(s.name, s.body, s.simulator, policy_of(s, n))
        for s in DEFAULT_SOURCES
        for n in range(per_source)
    }


def test_the_default_split_holds_out_whole_bodies_and_episodes_of_the_others():
    clips = _default_clips()
    split = make_split(clips, seed=0)
    parts = [set(split.train), set(split.held_out_episodes), set(split.held_out_sources_videos)]
    assert sum(len(p) for p in parts) == len(clips) == len(set.union(*parts))
    held = set(split.held_out_bodies)
    assert len(held) == 2 * HELD_OUT_BODIES
    assert {b for b in held if b.startswith("dmc-")} and {b for b in held if b.startswith("mw-")}
    for video_id, clip in clips.items():  # a held-out body has no video in training
        assert (clip.body in held) == (video_id in parts[2])
        assert (clip.body in held) == (clip.source in split.held_out_sources)
    dog = {s.name for s in DEFAULT_SOURCES if s.domain == "dog"}
    assert dog <= set(split.held_out_sources) or not dog & set(split.held_out_sources)
    trained = {c.source for v, c in clips.items() if v in parts[0]}
    for source in trained:  # every training source keeps 10% back, of every policy
        ids = {v for v, c in clips.items() if c.source == source}
        assert len(ids & parts[1]) == len(ids) // 10
        for policy in source_by_name(source).policies:
            assert any(clips[v].policy == policy for v in ids & parts[1])
    assert make_split(clips, seed=0) == split
    assert make_split(clips, seed=1).held_out_bodies != split.held_out_bodies


def test_a_group_always_keeps_a_body_for_training():
    clips = {f"a-{n}": Clip("a", "a", "g", "ou") for n in range(4)}
    clips.update({f"b-{n}": Clip("b", "b", "h", "ou") for n in range(4)})
    clips["a-4"] = Clip("a", "a", "g", "held")
    split = make_split(clips, seed=0)
    assert split.held_out_bodies == () and len(split.held_out_episodes) == 2
    both = make_split(clips, seed=0, held_out_episodes=0.4).held_out_episodes
    assert "a-4" in both and len([v for v in both if v.startswith("a-")]) == 2  # both policies
    assert split.part_of("a-0") in ("train", "held_out_episodes") and split.part_of("c") is None
    assert make_split(clips, held_out_episodes=0.0).held_out_episodes == ()
    with pytest.raises(ValueError, match="held_out_episodes"):
        make_split(clips, held_out_episodes=1.0)
    with pytest.raises(ValueError, match="held_out_bodies"):
        make_split(clips, held_out_bodies=-1)


def test_split_round_trips_and_bad_files_are_refused(tmp_path):
    split = make_split(_default_clips(6), seed=3)
    path = write_split(tmp_path, split)
    assert read_split(tmp_path) == read_split(path) == split
    assert set(split.validation) == set(split.held_out_episodes) | set(
        split.held_out_sources_videos)
    stored = json.loads(path.read_text())
    assert stored["counts"]["train"] == len(split.train)
    with pytest.raises(ValueError, match="no split.json"):
        read_split(tmp_path / "nowhere")
    bad = tmp_path / "bad"
    bad.mkdir()
    for broken, match in (
        ({**stored, "format": 99}, "format"),
        ({**stored, "train": stored["train"] + stored["held_out_episodes"][:1]}, "more than one"),
        ({**stored, "held_out_episodes": "x"}, "list of strings"),
    ):
        (bad / SPLIT_FILE).write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=match):
            read_split(bad)
    (bad / SPLIT_FILE).write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_split(bad)


def test_videos_write_the_split_and_extract_carries_it_into_the_cache(tmp_path):
    sources = [source_by_name(n) for n in ("dmc-reacher-easy", "dmc-pendulum-swingup",
                                           "mw-window-open", "mw-faucet-open")]
    corpus = tmp_path / "videos"
    render_corpus(corpus, videos_per_source=4, frames=6, image_size=32, sources=sources,
                  progress=False)
    split = read_split(corpus)
    assert split.held_out_sources and split.train and split.held_out_episodes
    cache = tmp_path / "cache"
    config = AtomicConfig(num_points=4, patch_size=8, image_size=32)
    extract_corpus(corpus, cache, config=config, min_frames=2, progress=False)
    assert (cache / SPLIT_FILE).read_bytes() == (corpus / SPLIT_FILE).read_bytes()
    assert read_split(cache) == split
    assert carry_split([], cache) is None and carry_split(corpus / "x.mp4", cache) is None
