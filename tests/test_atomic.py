"""Behaviour of the atomic-action extractor (drp_envs.atomic) through its public interface."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from drp_envs.atomic import (
    ATOMIC_KEYS,
    AtomicActionExtractor,
    AtomicConfig,
    DISFlow,
    MotionForeground,
    clip_tracks,
    draw_clip,
    draw_keypoints,
    empty_tokens,
    extract_clip,
    make_flow,
)

S = 64


def texture(size: int, seed: int = 0, sigma: float = 2.0) -> np.ndarray:
    """Smoothed random noise, uint8 [size, size], full contrast."""
    noise = np.random.default_rng(seed).random((size, size)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), sigma)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    return (smooth * 255).astype(np.uint8)


def rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[..., None], 3, axis=-1)


def shifted_frames(steps: int, dx: float, dy: float, seed: int = 0) -> np.ndarray:
    """Frames of a texture translated by (dx, dy) pixels per step (bilinear), uint8 [T, S, S, 3]."""
    big = texture(2 * S, seed)
    frames = []
    for t in range(steps):
        warp = np.float32([[1, 0, dx * t], [0, 1, dy * t]])
        moved = cv2.warpAffine(big, warp, (2 * S, 2 * S), flags=cv2.INTER_LINEAR)
        frames.append(rgb(moved[S // 2 : S // 2 + S, S // 2 : S // 2 + S]))
    return np.stack(frames)


def square_scene(xs: list[int], y: int = 22, side: int = 20, seed: int = 1):
    """A textured square at x = xs[t] on a flat background: frames [T,S,S,3], masks [T,S,S]."""
    patch = texture(side, seed, sigma=1.5)
    frames = np.full((len(xs), S, S, 3), 128, np.uint8)
    masks = np.zeros((len(xs), S, S), bool)
    for t, x in enumerate(xs):
        frames[t, y : y + side, x : x + side] = rgb(patch)
        masks[t, y : y + side, x : x + side] = True
    return frames, masks


CENTRE = np.zeros((S, S), bool)
CENTRE[16:48, 16:48] = True
# A fixed mask over a texture that moves everywhere is no foreground of the motion: with it the
# flow must see the whole frame, not the frame blanked outside the mask.
WHOLE_FRAME_FLOW = AtomicConfig(flow_on_foreground=False)


def test_reset_is_zero_and_step_has_contract_shapes_dtypes_ranges():
    cfg = AtomicConfig(num_points=16, patch_size=16, image_size=S)
    ext = AtomicActionExtractor(cfg)
    frames = shifted_frames(3, 1.0, 0.5)
    tokens = ext.reset(frames[0], foreground=CENTRE, seed=0)
    shapes = {"atomic_flow": (16, 16, 16, 2), "atomic_coords": (16, 2), "atomic_mask": (16,)}
    assert set(tokens) == set(ATOMIC_KEYS)
    for key, shape in shapes.items():
        assert tokens[key].shape == shape and tokens[key].dtype == np.float32
        assert not tokens[key].any()
    for frame in frames[1:]:
        tokens = ext.step(frame, foreground=CENTRE)
        for key, shape in shapes.items():
            assert tokens[key].shape == shape and tokens[key].dtype == np.float32
        assert set(np.unique(tokens["atomic_mask"])) <= {0.0, 1.0}
        assert tokens["atomic_mask"].sum() == 16
        assert np.all((tokens["atomic_coords"] >= 0) & (tokens["atomic_coords"] <= 1))
        assert np.all(np.isfinite(tokens["atomic_flow"]))
        assert np.abs(tokens["atomic_flow"]).max() <= S
    assert all(empty_tokens(cfg)[k].shape == shapes[k] for k in ATOMIC_KEYS)
    assert empty_tokens(cfg, 5)["atomic_flow"].shape == (5, 16, 16, 16, 2)


@pytest.mark.parametrize("dx, dy", [(2.0, -1.0), (1.5, 0.5), (-0.7, 1.3)])
def test_flow_patches_recover_a_known_shift(dx, dy):
    frames = shifted_frames(4, dx, dy)
    tokens = extract_clip(
        frames, foreground=np.stack([CENTRE] * 4), config=WHOLE_FRAME_FLOW, seed=0
    )
    p = AtomicConfig().patch_size
    for t in range(1, 4):
        valid = tokens["atomic_mask"][t] > 0
        assert valid.sum() == 16
        centres = tokens["atomic_flow"][t][valid, p // 2, p // 2]
        assert np.abs(centres.mean(axis=0) - [dx, dy]).max() < 0.3


def test_patch_is_the_zero_padded_window_of_the_flow_around_the_rounded_point():
    corner = np.zeros((S, S), bool)
    corner[:6, :6] = True  # points near the border: their windows reach outside the frame
    corner[50:, 40:] = True
    frames = shifted_frames(3, 1.0, 1.0)
    cfg = AtomicConfig(num_points=8, patch_size=12)
    ext = AtomicActionExtractor(cfg)
    ext.reset(frames[0], foreground=corner, seed=0)
    for frame in frames[1:]:
        tokens = ext.step(frame, foreground=corner)
        padded = np.pad(ext.last_flow, ((12, 12), (12, 12), (0, 0)))
        for k in np.flatnonzero(tokens["atomic_mask"]):
            x, y = np.rint(tokens["atomic_coords"][k] * (S - 1)).astype(int)
            window = padded[12 + y - 6 : 12 + y + 6, 12 + x - 6 : 12 + x + 6]
            np.testing.assert_array_equal(tokens["atomic_flow"][k], window)


def test_coords_are_positions_in_the_previous_frame_inside_its_foreground():
    xs = [8 + 2 * t for t in range(10)]  # the square moves 2 px right per step
    frames, masks = square_scene(xs)
    ext = AtomicActionExtractor(AtomicConfig(min_motion_std=0.0))
    ext.reset(frames[0], foreground=masks[0], seed=0)
    previous = None
    for t in range(1, len(frames)):
        tokens = ext.step(frames[t], foreground=masks[t])
        valid = tokens["atomic_mask"] > 0
        assert valid.sum() > 8
        pix = np.rint(tokens["atomic_coords"][valid] * (S - 1)).astype(int)
        assert masks[t - 1][pix[:, 1], pix[:, 0]].all()  # inside the foreground of o_{t-1}
        if previous is not None:  # tracked points moved with the square between frames
            kept = valid & (ext.tracker.ages > 1) & (previous["atomic_mask"] > 0)
            assert kept.sum() > 8
            moved = (tokens["atomic_coords"][kept] - previous["atomic_coords"][kept]) * (S - 1)
            np.testing.assert_allclose(np.median(moved, axis=0), [2.0, 0.0], atol=0.3)
        previous = tokens


def test_points_keep_their_distance_and_stay_in_a_featureless_foreground():
    frames = np.full((2, S, S, 3), 90, np.uint8)  # no texture: no good features at all
    frames[:, 10:40, 10:40] = 200
    fg = np.zeros((S, S), bool)
    fg[14:36, 14:36] = True  # flat inside: points come from random foreground pixels
    cfg = AtomicConfig(min_distance=4.0)
    tokens = extract_clip(frames, foreground=np.stack([fg, fg]), config=cfg, seed=0)
    valid = tokens["atomic_mask"][1] > 0
    assert valid.sum() == 16
    pix = tokens["atomic_coords"][1][valid] * (S - 1)
    assert fg[np.rint(pix[:, 1]).astype(int), np.rint(pix[:, 0]).astype(int)].all()
    dist = np.linalg.norm(pix[:, None] - pix[None], axis=-1) + np.eye(len(pix)) * 1e9
    assert dist.min() >= 4.0 - 1e-4


def test_empty_foreground_gives_masked_tokens():
    frames = shifted_frames(3, 1.0, 0.0)
    empty = np.zeros((3, S, S), bool)
    tokens = extract_clip(frames, foreground=empty, seed=0)
    assert not tokens["atomic_mask"].any()
    assert not tokens["atomic_flow"].any() and not tokens["atomic_coords"].any()


def test_extract_clip_equals_reset_then_steps_bitwise():
    xs = [6 + 2 * t for t in range(8)]
    frames, masks = square_scene(xs)
    for fg in (None, masks):
        cfg = AtomicConfig(motion_window=3, clip_tracking="online")
        clip = extract_clip(frames, foreground=fg, config=cfg, seed=7)
        ext = AtomicActionExtractor(cfg)
        steps = [ext.reset(frames[0], foreground=None if fg is None else fg[0], seed=7)]
        for t in range(1, len(frames)):
            steps.append(ext.step(frames[t], foreground=None if fg is None else fg[t]))
        for key in ATOMIC_KEYS:
            assert clip[key].shape[0] == len(frames)
            np.testing.assert_array_equal(clip[key], np.stack([s[key] for s in steps]))


def test_same_seed_same_tokens_different_seed_different_points():
    frames = shifted_frames(5, 1.0, 0.5)
    fg = np.stack([CENTRE] * 5)
    a = extract_clip(frames, foreground=fg, seed=1)
    b = extract_clip(frames, foreground=fg, seed=1)
    c = extract_clip(frames, foreground=fg, seed=2)
    for key in ATOMIC_KEYS:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["atomic_coords"][1], c["atomic_coords"][1])
    as_uint8 = extract_clip(frames, foreground=fg.astype(np.uint8) * 255, seed=1)
    for key in ATOMIC_KEYS:
        np.testing.assert_array_equal(a[key], as_uint8[key])


def test_a_point_whose_region_stops_moving_for_a_window_is_resampled():
    window = 4
    xs = [6 + 2 * t for t in range(6)] + [16] * 12  # moves until frame 5, then stands still
    frames, masks = square_scene(xs)
    for min_std, expect_resampling in ((0.5, True), (0.0, False)):
        cfg = AtomicConfig(motion_window=window, min_motion_std=min_std, min_motion_share=0.0)
        ext = AtomicActionExtractor(cfg)
        ext.reset(frames[0], foreground=masks[0], seed=0)
        ages, resampled = [], []  # index t: after the step whose tokens start at frame t
        for t in range(1, len(frames)):
            ext.step(frames[t], foreground=masks[t])
            ages.append(ext.tracker.ages.copy())
            resampled.append(ext.tracker.resampled)
        ages, resampled = np.array(ages), np.array(resampled)
        first_still_window = 5 + window - 1  # frames 5..8 hold the same positions
        assert not resampled[1:first_still_window].any()  # moving points are kept
        if expect_resampling:
            assert resampled[first_still_window].all()
            # From then on no point survives a full window without motion.
            assert ages[first_still_window:].max() <= window
        else:
            assert not resampled[1:].any()
            assert np.all(np.diff(ages, axis=0) == 1)


def test_motion_foreground_finds_the_moving_square():
    xs = [10 + 3 * t for t in range(3)]
    frames, masks = square_scene(xs)
    frames[:, :, :, :] = np.where(masks[..., None], frames, rgb(texture(S, seed=5)))
    mf = MotionForeground(min_flow=0.5, kernel=3)
    ext = AtomicActionExtractor(AtomicConfig())
    ext.reset(frames[0], seed=0)
    tokens = ext.step(frames[1])
    mask = mf(frames[0], frames[1], ext.last_flow)
    assert mask.dtype == np.bool_ and mask.shape == (S, S)
    inside = (mask & masks[0]).sum() / masks[0].sum()
    outside = (mask & ~masks[0]).sum() / (~masks[0]).sum()
    assert inside > 0.6 and outside < 0.1
    valid = tokens["atomic_mask"] > 0
    assert valid.sum() == 16
    pix = np.rint(tokens["atomic_coords"][valid] * (S - 1)).astype(int)
    assert mask[pix[:, 1], pix[:, 0]].all()
    still = np.repeat(frames[:1], 2, axis=0)
    assert not mf(still[0], still[1], np.zeros((S, S, 2), np.float32)).any()


def test_global_mode_gives_one_token_of_the_resized_flow():
    cfg = AtomicConfig(num_points=16, patch_size=16, mode="global")
    assert cfg.tokens_per_frame == 1 and AtomicConfig().tokens_per_frame == 16
    frames = shifted_frames(3, 1.5, -0.5)
    ext = AtomicActionExtractor(cfg)
    tokens = ext.reset(frames[0], seed=0)
    assert tokens["atomic_flow"].shape == (1, 16, 16, 2) and not tokens["atomic_mask"].any()
    for frame in frames[1:]:
        tokens = ext.step(frame)
        assert tokens["atomic_flow"].shape == (1, 16, 16, 2)
        np.testing.assert_array_equal(tokens["atomic_coords"], [[0.5, 0.5]])
        np.testing.assert_array_equal(tokens["atomic_mask"], [1.0])
        expected = cv2.resize(ext.last_flow, (16, 16), interpolation=cv2.INTER_AREA) * 0.25
        np.testing.assert_allclose(tokens["atomic_flow"][0], expected, atol=1e-6)
        interior = tokens["atomic_flow"][0, 4:12, 4:12].reshape(-1, 2).mean(axis=0)
        np.testing.assert_allclose(interior, [1.5 * 0.25, -0.5 * 0.25], atol=0.05)
    assert extract_clip(frames, config=cfg)["atomic_flow"].shape == (3, 1, 16, 16, 2)


def test_draw_keypoints_marks_the_points_on_an_upscaled_frame():
    frames = shifted_frames(3, 2.0, 1.0)
    tokens = extract_clip(frames, foreground=np.stack([CENTRE] * 3), seed=0)
    step = {k: v[1] for k, v in tokens.items()}
    image = draw_keypoints(frames[0], step, scale=4)
    assert image.shape == (4 * S, 4 * S, 3) and image.dtype == np.uint8
    plain = cv2.resize(frames[0], (4 * S, 4 * S), interpolation=cv2.INTER_NEAREST)
    x, y = ((step["atomic_coords"][0] * (S - 1) + 0.5) * 4).astype(int)
    assert np.any(image[y, x] != plain[y, x])
    np.testing.assert_array_equal(
        draw_keypoints(frames[0], {k: v[0] for k, v in tokens.items()}), plain
    )
    assert draw_clip(frames, tokens, scale=2).shape == (3, 2 * S, 2 * S, 3)


def test_bad_frames_and_masks_raise_value_error():
    ext = AtomicActionExtractor(AtomicConfig())
    good = shifted_frames(1, 0, 0)[0]
    with pytest.raises(RuntimeError):
        ext.step(good)
    for bad in (good[:32], good.astype(np.float32), good[..., 0], good.tolist()):
        with pytest.raises(ValueError):
            ext.reset(bad, seed=0)
    ext.reset(good, seed=0)
    with pytest.raises(ValueError):
        ext.step(good[:, :32])
    for bad_mask in (np.ones((32, 32), bool), np.ones((S, S), np.float32)):
        with pytest.raises(ValueError):
            ext.step(good, foreground=bad_mask)
    with pytest.raises(ValueError):
        extract_clip(good)  # a frame, not a clip
    with pytest.raises(ValueError):
        extract_clip(np.stack([good, good]), foreground=np.ones((3, S, S), bool))


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_points", 0),
        ("num_points", 2.5),
        ("num_points", True),
        ("patch_size", 0),
        ("patch_size", 128),
        ("image_size", 4),
        ("mode", "patches"),
        ("motion_window", 1),
        ("min_motion_std", -0.1),
        ("min_distance", -1.0),
        ("feature_quality", 0.0),
        ("feature_quality", 1.5),
        ("lk_window", 8),
        ("lk_levels", -1),
        ("track_max_error", 0.0),
        ("foreground_min_flow", -1.0),
        ("foreground_kernel", 0),
        ("dis_preset", "slow"),
        ("dis_refinement", -1),
        ("dis_patch_stride", 0),
        ("flow", "raft"),
    ],
)
def test_bad_config_values_raise_value_error(field, value):
    with pytest.raises(ValueError, match=field):
        AtomicConfig(**{field: value})


class FarnebackFlow:
    """A second real flow model through the FlowEstimator interface (OpenCV Farneback)."""

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        prev = cv2.cvtColor(prev_rgb, cv2.COLOR_RGB2GRAY)
        nxt = cv2.cvtColor(next_rgb, cv2.COLOR_RGB2GRAY)
        return cv2.calcOpticalFlowFarneback(prev, nxt, None, 0.5, 2, 9, 3, 5, 1.1, 0)


def test_a_plugged_in_flow_model_is_used_and_its_output_checked():
    frames = shifted_frames(2, 1.0, -1.0)
    ext = AtomicActionExtractor(WHOLE_FRAME_FLOW, flow=FarnebackFlow())
    ext.reset(frames[0], foreground=CENTRE, seed=0)
    tokens = ext.step(frames[1], foreground=CENTRE)
    np.testing.assert_array_equal(ext.last_flow, FarnebackFlow()(frames[0], frames[1]))
    centres = tokens["atomic_flow"][:, 8, 8][tokens["atomic_mask"] > 0]
    assert np.abs(centres.mean(axis=0) - [1.0, -1.0]).max() < 0.3
    broken = AtomicActionExtractor(AtomicConfig(), flow=lambda a, b: np.zeros((S, S)))
    broken.reset(frames[0], seed=0)
    with pytest.raises(ValueError, match="flow estimator"):
        broken.step(frames[1])
    with pytest.raises(ValueError, match="seed"):
        ext.reset(frames[0], seed="zero")


def test_a_copied_extractor_continues_identically():
    frames = shifted_frames(6, 1.0, 0.5)
    ext = AtomicActionExtractor(AtomicConfig())
    ext.reset(frames[0], foreground=CENTRE, seed=3)
    for frame in frames[1:3]:
        ext.step(frame, foreground=CENTRE)
    twin = pickle.loads(pickle.dumps(ext))
    for frame in frames[3:]:
        a, b = ext.step(frame, foreground=CENTRE), twin.step(frame, foreground=CENTRE)
        for key in ATOMIC_KEYS:
            np.testing.assert_array_equal(a[key], b[key])


class ConstantFlow:
    """A flow model that reports the same displacement everywhere, right or wrong."""

    def __init__(self, dx: float, dy: float) -> None:
        self.value = np.array([dx, dy], np.float32)

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.value, (S, S, 2)).copy()


@pytest.mark.parametrize(
    ("reported", "kept"), [((2.0, 0.0), True), ((2.5, 0.5), True), ((-2.0, 0.0), False)]
)
def test_points_whose_tracked_motion_disagrees_with_the_flow_are_dropped(reported, kept):
    # The texture truly moves 2 px right a step; Lucas-Kanade sees that. A flow model that
    # agrees (within track_max_error = 2 px) keeps the points; one that says "left" loses them.
    frames = shifted_frames(5, 2.0, 0.0)
    masks = np.zeros((5, S, S), bool)
    for t in range(5):
        masks[t, 16:48, 12 + 2 * t : 40 + 2 * t] = True  # the foreground moves with the texture
    cfg = AtomicConfig(min_motion_std=0.0, tracker="lk", snap_distance=0.0)
    ext = AtomicActionExtractor(cfg, flow=ConstantFlow(*reported))
    ext.reset(frames[0], foreground=masks[0], seed=0)
    ext.step(frames[1], foreground=masks[1])
    for t in range(2, 5):
        ext.step(frames[t], foreground=masks[t])
        assert ext.tracker.resampled.sum() == (0 if kept else 16)


def test_dis_flow_options_are_applied_checked_and_survive_pickling():
    frames = shifted_frames(2, 1.0, 0.0)
    default = DISFlow("medium")
    fast = DISFlow("medium", refinement=0, patch_stride=4)
    assert not np.array_equal(default(frames[0], frames[1]), fast(frames[0], frames[1]))
    again = pickle.loads(pickle.dumps(fast))
    np.testing.assert_array_equal(again(frames[0], frames[1]), fast(frames[0], frames[1]))
    for kwargs in ({"refinement": -1}, {"patch_stride": 0}, {"refinement": 1.5}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            DISFlow("medium", **kwargs)


def test_feature_quality_puts_new_points_on_good_features_first():
    frame = np.full((S, S, 3), 100, np.uint8)
    yy, xx = np.mgrid[0:8, 0:8]
    frame[20:28, 20:28] = rgb((((yy // 2 + xx // 2) % 2) * 255).astype(np.uint8))  # a checker
    fg = np.zeros((S, S), bool)
    fg[6:58, 6:58] = True  # flat everywhere but the checker
    frames = np.stack([frame, frame])
    near_checker = []
    for quality in (0.01, None):
        cfg = AtomicConfig(
            num_points=4, feature_quality=quality, min_motion_std=0.0, clip_tracking="online"
        )
        tokens = extract_clip(frames, foreground=np.stack([fg, fg]), config=cfg, seed=0)
        pix = tokens["atomic_coords"][1] * (S - 1)
        near_checker.append(np.all((pix >= 17.5) & (pix <= 29.5), axis=1).sum())
    assert near_checker == [4, 0]


def test_flow_tracker_moves_points_by_the_given_flow_and_keeps_them():
    frames = shifted_frames(6, 1.0, 0.5)
    fg = np.ones((6, S, S), bool)
    ext = AtomicActionExtractor(AtomicConfig(min_motion_std=0.0))
    assert ext.config.tracker == "flow"
    ext.reset(frames[0], foreground=fg[0], seed=0)
    exact = np.broadcast_to(np.float32([1.0, 0.5]), (S, S, 2)).copy()
    first = ext.step(frames[1], foreground=fg[1], flow=exact)
    np.testing.assert_array_equal(ext.last_flow, exact)  # the given flow, not an estimate
    second = ext.step(frames[2], foreground=fg[2], flow=exact)
    kept = (first["atomic_mask"] > 0) & ~ext.tracker.resampled
    moved = (second["atomic_coords"] - first["atomic_coords"])[kept] * (S - 1)
    inside = np.all(first["atomic_coords"][kept] * (S - 1) < S - 3, axis=1)
    assert inside.sum() >= 8
    np.testing.assert_allclose(moved[inside], np.broadcast_to([1.0, 0.5], moved[inside].shape),
                               atol=1e-4)
    with pytest.raises(ValueError, match="given flow"):
        ext.step(frames[3], foreground=fg[3], flow=np.zeros((S, S), np.float32))


def test_a_point_that_slides_off_a_thin_limb_is_snapped_back_or_dropped_beyond_reach():
    frames = np.full((3, S, S, 3), 100, np.uint8)
    limb = np.zeros((S, S), bool)
    limb[30:33, 10:54] = True  # a horizontal limb, 3 px thick
    drift = np.broadcast_to(np.float32([0.0, 2.0]), (S, S, 2)).copy()  # says "2 px down"
    for snap, kept in ((2.0, True), (0.0, False)):
        cfg = AtomicConfig(num_points=4, min_motion_std=0.0, snap_distance=snap)
        ext = AtomicActionExtractor(cfg)
        ext.reset(frames[0], foreground=limb, seed=0)
        ext.step(frames[1], foreground=limb, flow=drift)  # points land up to 2 px below
        tokens = ext.step(frames[2], foreground=limb, flow=drift)
        pix = np.rint(tokens["atomic_coords"] * (S - 1)).astype(int)
        assert limb[pix[:, 1], pix[:, 0]].all()  # whatever happens, points are on the limb
        assert (not ext.tracker.resampled.any()) == kept


def test_relative_motion_filter_keeps_a_slow_body_and_drops_a_still_point_among_movers():
    window = 4
    frames = np.full((12, S, S, 3), 100, np.uint8)
    fg = np.ones((12, S, S), bool)
    slow = np.broadcast_to(np.float32([0.05, 0.0]), (S, S, 2)).copy()  # everything creeps
    mixed = slow * 40  # 2 px a step, but the left half stands still
    mixed[:, : S // 2] = 0
    for flow, expect_drops in ((slow, False), (mixed, True)):
        cfg = AtomicConfig(motion_window=window, min_motion_std=0.5, min_motion_share=0.25)
        ext = AtomicActionExtractor(cfg)
        ext.reset(frames[0], foreground=fg[0], seed=0)
        drops = []
        for t in range(1, 10):
            tokens = ext.step(frames[t], foreground=fg[t], flow=flow)
            x = tokens["atomic_coords"][:, 0] * (S - 1)
            if t > 1:  # the first step fills every slot
                drops.append(ext.tracker.resampled & (x < S // 2 - 1))
        assert np.any(drops) == expect_drops
    absolute = AtomicActionExtractor(AtomicConfig(motion_window=window, min_motion_std=0.5,
                                                  min_motion_share=0.0))
    absolute.reset(frames[0], foreground=fg[0], seed=0)
    for t in range(1, 10):
        absolute.step(frames[t], foreground=fg[t], flow=slow)
    assert absolute.tracker.ages.max() <= window  # the absolute test alone kills a slow body


class RecordingFlow:
    """Zero flow that remembers the frames it was given."""

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        self.seen = (prev_rgb.copy(), next_rgb.copy())
        return np.zeros((S, S, 2), np.float32)


def test_flow_on_foreground_blanks_the_background_of_both_frames_only_when_both_masks_exist():
    frames = shifted_frames(3, 1.0, 0.0)
    a, b = np.zeros((S, S), bool), np.zeros((S, S), bool)
    a[20:30, 20:30], b[20:30, 22:32] = True, True
    for config, blanked in ((AtomicConfig(), True), (WHOLE_FRAME_FLOW, False)):
        flow = RecordingFlow()
        ext = AtomicActionExtractor(config, flow=flow)
        ext.reset(frames[0], foreground=a, seed=0)
        ext.step(frames[1], foreground=b)
        prev, nxt = flow.seen
        grown_a = cv2.dilate(a.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert (not prev[~grown_a].any()) == blanked and (not nxt[:, :19].any()) == blanked
        np.testing.assert_array_equal(prev[grown_a], frames[0][grown_a])
        ext.step(frames[2])  # no mask for the new frame: the whole frames are used
        assert flow.seen[1][:, :19].any()


class BatchedRecordingFlow:
    """The default DIS through a ``batch`` method, counting the calls (as the learned flow is
    called)."""

    def __init__(self) -> None:
        self.dis, self.calls = make_flow(AtomicConfig()), 0

    def batch(self, prevs: np.ndarray, nexts: np.ndarray) -> np.ndarray:
        self.calls += 1
        return np.stack([self.dis(a, b) for a, b in zip(prevs, nexts, strict=True)])


def test_estimate_flows_blanks_each_pair_as_estimate_flow_does_and_batches_the_model():
    frames = shifted_frames(4, 1.0, 0.5)
    masks = np.zeros((4, S, S), bool)
    for t in range(4):
        masks[t, 16:40, 12 + t : 36 + t] = True
    ext = AtomicActionExtractor(AtomicConfig())
    flows = ext.estimate_flows(frames[:-1], frames[1:], masks[:-1], masks[1:])
    for t in range(3):
        one = ext.estimate_flow(frames[t], frames[t + 1], masks[t], masks[t + 1])
        np.testing.assert_array_equal(flows[t], one)
    assert not np.array_equal(flows[0], ext.estimate_flow(frames[0], frames[1]))  # blanked
    batched = BatchedRecordingFlow()
    tokens = extract_clip(frames, masks, seed=0, extractor=AtomicActionExtractor(flow=batched))
    assert batched.calls == 1  # a clip's forward and backward flows in one call
    plain = extract_clip(frames, masks, seed=0)
    for key in plain:
        np.testing.assert_array_equal(tokens[key], plain[key])


def test_bidirectional_clip_tracking_keeps_each_slot_on_one_point_that_follows_the_motion():
    xs = [4 + t for t in range(30)]  # the square moves 1 px right per frame
    frames, masks = square_scene(xs)
    cfg = AtomicConfig(num_points=8)
    assert cfg.clip_tracking == "bidirectional"
    ext = AtomicActionExtractor(cfg)
    tracks, forward = clip_tracks(frames, None, ext, seed=0)  # motion foreground, as videos
    assert forward.shape == (29, S, S, 2)
    assert tracks.valid.all()
    assert (tracks.point_ids == tracks.point_ids[0]).all()  # never replaced
    start = np.rint(tracks.positions[0]).astype(int)
    on = masks[0][start[:, 1], start[:, 0]]  # (the motion mask also holds a halo around it)
    assert on.sum() >= 3
    moved = tracks.positions[-1, on] - tracks.positions[0, on]
    np.testing.assert_allclose(np.median(moved, axis=0), [29.0, 0.0], atol=1.5)
    tokens = extract_clip(frames, config=cfg, seed=0)
    np.testing.assert_allclose(tokens["atomic_coords"][1:], tracks.positions[:-1] / (S - 1),
                               atol=1e-6)
    p = cfg.patch_size
    centre = tokens["atomic_flow"][1:, :, p // 2, p // 2]
    np.testing.assert_allclose(np.median(centre.reshape(-1, 2), axis=0), [1.0, 0.0], atol=0.3)
    assert not tokens["atomic_mask"][0].any() and tokens["atomic_mask"][1:].all()


def test_bidirectional_tracking_replaces_a_point_only_where_it_is_lost():
    # The square slides out through the right edge: points on it are lost one after another,
    # and a slot's point changes only where its point left the frame.
    side, steps = 16, 20
    patch = rgb(texture(side, 1, sigma=1.5))
    frames = np.full((steps, S, S, 3), 128, np.uint8)
    masks = np.zeros((steps, S, S), bool)
    for t in range(steps):
        x = 30 + 2 * t
        canvas = np.full((S, 2 * S, 3), 128, np.uint8)
        canvas[22 : 22 + side, x : x + side] = patch
        frames[t] = canvas[:, :S]
        masks[t, 22 : 22 + side, x : min(x + side, S)] = True
    cfg = AtomicConfig(num_points=6)
    tracks, _ = clip_tracks(frames, masks, AtomicActionExtractor(cfg), seed=1)
    changed = np.diff(tracks.point_ids, axis=0) != 0
    assert changed.any()  # points left and were replaced
    for t, k in zip(*np.nonzero(changed), strict=True):
        assert tracks.positions[t, k, 0] + 2 > S - 1.5  # only at the border
    ix = np.rint(tracks.positions).astype(int)
    on = masks[np.arange(steps)[:, None], ix[..., 1], ix[..., 0]]
    assert on[tracks.valid].mean() > 0.85  # the points stay on the square (or its border)
