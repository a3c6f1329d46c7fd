"""Atomic actions measured against the simulator's ground truth, for every DRP environment.

The reference comes from the simulator's own state (:mod:`drp_envs.ground_truth`: segmentation
and depth unprojected into each body's frame, moved with the body, projected back), never from
the extractor. Each environment runs ``--steps`` steps per variant from the same seed: uniform
random actions on DMC, Meta-World's scripted policy of the task plus Gaussian noise (sigma
``--noise``) on Meta-World, so that the arm does something. Per variant it reports, over all
valid slots of all steps:

    centre      median end-point error (px) of the flow at the patch centre (the point's
                rounded pixel), and of zero flow at the same places ("zero"); ratio = est/zero
    robot       the same over the patch's pixels that show the robot in o_{t-1}
    track       median distance (px) between a slot's position and the true position of the
                surface point it started on, over the steps where the tracker kept the slot
    persist     mean number of consecutive steps a slot shows one surface point (a slot ends
                when the tracker drops or resamples it, or it is > 2 px off its point)
    cont        share of valid slots that continue their point at the next step
    valid       share of the K slots that are valid
    cover       share of the robot's pixels in o_{t-1} inside at least one valid patch
    ms          time inside the extractor per step

Variants are extractor settings (AtomicConfig fields) on the env's defaults (``default``:
flow on the foreground, points moved by the flow, snapped back onto the foreground, relative
motion filter; ``lk``: the earlier default, Lucas-Kanade checked against the flow; ``learned``:
the learned flow network in place of DIS, ``learned-raw`` without blanking the background);
``simulator`` is the environment's ``atomic_source="simulator"`` mode (exact flow, points moved
by it): an upper bound, not an estimate. ``clip`` re-extracts the rendered frames as
``drp extract`` does a video (bidirectional tracking through clips of 60 frames, motion
foreground; ``clip+fg``: with the simulator's masks; ``clip-learned`` and ``clip-learned+fg``:
the same with the learned flow; ``clip-learned-fg0.1``: with the motion foreground's
``foreground_min_flow`` at 0.1 px), judged by the same ground truth.

With ``--flow-study`` it also measures dense flow alone against the exact flow on the robot's
pixels: DIS (the default settings, OpenCV's stock medium and fast presets) and Farneback, on the
64 x 64 frames and on the same states rendered at 128 and 256 (flow averaged back to 64 x 64),
each with and without the background blanked by the foreground masks. Where OpenCV's contrib
module is installed (``opencv-contrib-python-headless`` in place of ``opencv-python-headless``;
not a dependency of the project) it adds TV-L1, DeepFlow and PCAFlow; ``--flow-methods`` and
``--flow-sizes`` pick a subset.

With ``--corpus DIR`` it also reports, over every 25-frame window (``--window``) of every video
of a corpus, the share of slots that keep one point through the whole window, for ``drp
extract``'s bidirectional tracking and for the step-by-step extractor. Run::

    MUJOCO_GL=egl python benchmarks/atomic_accuracy.py
    MUJOCO_GL=egl python benchmarks/atomic_accuracy.py --envs DRP/WalkerRun-v0 --steps 150 \
        --variants default flow-track
    MUJOCO_GL=egl python benchmarks/atomic_accuracy.py --variants --corpus data/sim-corpus
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import drp_envs  # noqa: E402
from drp_envs.atomic import (  # noqa: E402
    AtomicActionExtractor,
    AtomicConfig,
    clip_tracks,
    tokens_from_tracks,
)
from drp_envs.ground_truth import BodyPoses, SceneGeometry, SurfacePoints, exact_flow  # noqa: E402
from drp_envs.registration import METAWORLD_TASKS  # noqa: E402

CONTINUE_PX = 2.0  # a slot continues its point while within this distance of it
CLIP_FRAMES = 60  # clip length of the "clip" variant (the simulator corpus's video length)

# name -> AtomicConfig overrides on the env's config ("atomic_source" selects the env mode).
VARIANTS: dict[str, dict] = {
    "default": {},
    "lk": {"tracker": "lk", "snap_distance": 0.0, "flow_on_foreground": False,
           "min_motion_share": 0.0},
    "lk+fg-flow": {"tracker": "lk", "snap_distance": 0.0, "min_motion_share": 0.0},
    "lk+fg+snap+share": {"tracker": "lk"},
    "dis-stock": {"dis_refinement": 5, "dis_patch_stride": 3},
    "dis-fast": {"dis_preset": "fast", "dis_refinement": 5},
    "flow-track": {"flow_on_foreground": False, "snap_distance": 0.0, "min_motion_share": 0.0},
    "flow-track+snap": {"flow_on_foreground": False, "min_motion_share": 0.0},
    "fg+flow+snap": {"min_motion_share": 0.0},
    "no-motion-filter": {"min_motion_std": 0.0},
    "simulator": {"atomic_source": "simulator"},
    "learned": {"flow": "learned"},  # the learned flow network (drp_envs.atomic.learned_flow)
    "learned-raw": {"flow": "learned", "flow_on_foreground": False},
    "clip": {},  # drp extract's bidirectional clip tracking of the frames, motion foreground
    "clip+fg": {},  # the same with the simulator's foreground masks
    "clip-learned": {"flow": "learned"},  # clip tracking with the learned flow
    "clip-learned+fg": {"flow": "learned"},
    # the motion foreground's threshold lowered to suit the learned flow's quiet background
    "clip-learned-fg0.1": {"flow": "learned", "foreground_min_flow": 0.1},
}
# Variants whose flow is estimated on the same states rendered larger (``RenderedFlow``):
# name -> (flow method of FLOW_METHODS or CONTRIB_FLOWS, render size). Measurement only: the
# environments estimate flow on their 64 x 64 frames (docs/atomic.md says why).
RENDERED_VARIANTS: dict[str, tuple[str, int]] = {
    "dis-stock@128": ("DIS medium (stock)", 128),
    "deepflow@64": ("DeepFlow", 64),
    "deepflow@128": ("DeepFlow", 128),
}


def _policy(env: gym.Env, seed: int, noise: float) -> Callable[[dict], np.ndarray]:
    """Random actions on DMC; Meta-World's scripted policy plus Gaussian noise."""
    rng = np.random.default_rng(seed)
    space = env.action_space
    backend = env.unwrapped.backend
    if getattr(backend, "task", None) in METAWORLD_TASKS.values():
        from metaworld.policies import ENV_POLICY_MAP

        scripted = ENV_POLICY_MAP[backend.task]()

        def act(info: dict) -> np.ndarray:
            action = scripted.get_action(info["state"]) + rng.normal(0, noise, space.shape)
            return np.clip(action, space.low, space.high).astype(np.float32)

        return act
    return lambda info: rng.uniform(space.low, space.high).astype(np.float32)


def _windows(field: np.ndarray, centres: np.ndarray, p: int) -> np.ndarray:
    """P x P windows of ``field`` [S, S, ...] around integer (x, y) ``centres``, zero outside."""
    b = p // 2
    pad = [(b, p - 1 - b), (b, p - 1 - b)] + [(0, 0)] * (field.ndim - 2)
    padded = np.pad(field, pad)
    return np.stack([padded[y : y + p, x : x + p] for x, y in centres])


class Tally:
    """Accumulates the figures of one (env, variant) run."""

    def __init__(self, k: int) -> None:
        self.centre, self.centre_zero = [], []
        self.robot, self.robot_zero = [], []
        self.track: list[float] = []
        self.runs: list[int] = []
        self.run = np.zeros(k, np.int64)
        self.continued = self.chances = 0
        self.valid: list[float] = []
        self.cover: list[float] = []
        self.seconds = 0.0
        self.steps = 0

    def close_run(self, k: int) -> None:
        if self.run[k]:
            self.runs.append(int(self.run[k]))
        self.run[k] = 0

    def row(self) -> dict[str, float]:
        med = lambda xs: float(np.median(np.concatenate(xs))) if xs else float("nan")  # noqa: E731
        centre, zero = med(self.centre), med(self.centre_zero)
        return {
            "centre": centre,
            "centre_zero": zero,
            "ratio": centre / zero if zero > 1e-3 else float("nan"),
            "robot": med(self.robot),
            "robot_zero": med(self.robot_zero),
            "track": float(np.median(self.track)) if self.track else float("nan"),
            "persist": float(np.mean(self.runs)) if self.runs else float("nan"),
            "cont": self.continued / self.chances if self.chances else float("nan"),
            "valid": float(np.mean(self.valid)),
            "cover": float(np.mean(self.cover)),
            "ms": 1000 * self.seconds / max(self.steps, 1),
        }


@dataclasses.dataclass
class Step:
    """One transition o_{t-1} -> o_t: the tokens, and the ground truth to judge them by."""

    tokens: dict[str, np.ndarray]
    new: np.ndarray  # bool [K]: slots whose point was (re)sampled in o_{t-1}
    robot: np.ndarray  # bool [S, S]: the robot's pixels in o_{t-1}
    flow: np.ndarray  # exact flow o_{t-1} -> o_t
    geometry: SceneGeometry  # of o_{t-1}
    poses: BodyPoses  # of o_{t-1}
    frame: np.ndarray  # o_t
    first: bool  # o_{t-1} is the first frame of an episode


def run_env(
    env_id: str, variant: str, steps: int, seed: int, noise: float
) -> tuple[list[Step], np.ndarray, float, AtomicConfig]:
    """``steps`` steps of ``env_id`` under ``variant``: the steps, the first frame, and the
    seconds spent inside the extractor."""
    overrides = dict(VARIANTS.get(variant, {}))
    source = overrides.pop("atomic_source", "estimated")
    env = gym.make(env_id, atomic_source=source)
    base = env.unwrapped
    seconds = 0.0
    rendered = None
    try:
        if variant in RENDERED_VARIANTS:
            name, size = RENDERED_VARIANTS[variant]
            rendered = RenderedFlow(base, flow_methods()[name](), size)
            base.extractor = AtomicActionExtractor(base.atomic_config, flow=rendered)
        elif overrides:
            config = dataclasses.replace(base.atomic_config, **overrides)
            base.extractor = AtomicActionExtractor(config)
        ext = base.extractor
        inner_step = ext.step

        def timed_step(*args, **kwargs):
            nonlocal seconds
            start = time.perf_counter()
            try:
                return inner_step(*args, **kwargs)
            finally:
                seconds += time.perf_counter() - start

        ext.step = timed_step
        sim = base.backend
        k = ext.config.num_points
        act = _policy(env, seed, noise)
        obs, info = env.reset(seed=seed)
        if rendered is not None:
            rendered.start()
        first_frame = obs["pixels"]
        geometry, poses = sim.scene_geometry(), sim.body_poses()
        records, first = [], True
        for _ in range(steps):
            robot = base.foreground.copy()
            obs, _, terminated, truncated, info = env.step(act(info))
            next_poses = sim.body_poses()
            flow = exact_flow(geometry, poses, next_poses, sim.camera_view())
            new = np.array(getattr(ext.tracker, "resampled", np.ones(k, bool)))
            tokens = {key: obs[key] for key in ("atomic_flow", "atomic_coords", "atomic_mask")}
            records.append(Step(tokens, new, robot, flow, geometry, poses, obs["pixels"], first))
            geometry, poses, first = sim.scene_geometry(), next_poses, False
            if terminated or truncated:
                obs, info = env.reset()
                if rendered is not None:
                    rendered.start()
                geometry, poses, first = sim.scene_geometry(), sim.body_poses(), True
        return records, first_frame, seconds, ext.config
    finally:
        if rendered is not None:
            rendered.close()
        env.close()


class RenderedFlow:
    """A flow estimator for ``RENDERED_VARIANTS``: it ignores the 64 x 64 frames it is given
    and estimates the flow on the same two states rendered at ``size`` (the previous one kept
    from the last call or :meth:`start`), blanked outside the env's dilated foreground masks
    as the defaults blank the 64 x 64 frames, then averages it back to 64 x 64. The render
    happens inside the call, i.e. at the state the env has just stepped to."""

    def __init__(self, base, method: Callable, size: int) -> None:
        self.base, self.method, self.size = base, method, size
        self._cache: dict = {}
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        image = _render_large(self.base.backend, self.size, self._cache)
        mask = cv2.dilate(self.base.foreground.astype(np.uint8), np.ones((3, 3), np.uint8))
        mask = cv2.resize(mask, (self.size, self.size), interpolation=cv2.INTER_NEAREST)
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), mask

    def start(self) -> None:
        """Render the state an episode starts from (call after every env reset)."""
        self._prev = self._frame()

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        import cv2

        if self._prev is None:
            raise RuntimeError("RenderedFlow.start() must follow every env reset")
        (a, keep_a), (b, keep_b) = self._prev, self._frame()
        self._prev = b, keep_b
        flow = np.asarray(self.method(a * keep_a, b * keep_b), np.float32)
        if self.size != 64:
            flow = cv2.resize(flow, (64, 64), interpolation=cv2.INTER_AREA) * (64 / self.size)
        return flow

    def close(self) -> None:
        for renderer in self._cache.values():
            renderer.close()


def evaluate(records: list[Step], config: AtomicConfig) -> Tally:
    """The figures of a run of steps against their ground truth."""
    s, p, k = config.image_size, config.patch_size, config.num_points
    tally = Tally(k)
    anchors: list[SurfacePoints | None] = [None] * k
    lo, hi = p // 2, p - p // 2
    for rec in records:
        if rec.first:
            for j in range(k):
                tally.close_run(j)
            anchors = [None] * k
        tally.steps += 1
        valid = rec.tokens["atomic_mask"] > 0
        pos = rec.tokens["atomic_coords"] * (s - 1)  # in o_{t-1}
        centre = np.clip(np.rint(pos).astype(np.intp), 0, s - 1)
        tally.valid.append(valid.mean())
        covered = np.zeros((s, s), bool)
        for j in np.flatnonzero(valid):
            x, y = centre[j]
            covered[max(0, y - lo) : y + hi, max(0, x - lo) : x + hi] = True
        tally.cover.append((covered & rec.robot).sum() / max(rec.robot.sum(), 1))
        if valid.any():
            c = centre[valid]
            truth = rec.flow[c[:, 1], c[:, 0]]
            est = rec.tokens["atomic_flow"][valid, p // 2, p // 2]
            tally.centre.append(np.linalg.norm(est - truth, axis=-1))
            tally.centre_zero.append(np.linalg.norm(truth, axis=-1))
            gt_win = _windows(rec.flow, c, p)
            on = _windows(rec.robot, c, p)
            diff = np.linalg.norm(rec.tokens["atomic_flow"][valid] - gt_win, axis=-1)
            tally.robot.append(diff[on])
            tally.robot_zero.append(np.linalg.norm(gt_win, axis=-1)[on])
        # Tracks: the surface point each slot started on, followed exactly.
        for j in range(k):
            if not valid[j]:
                tally.close_run(j)
                anchors[j] = None
                continue
            if anchors[j] is not None and not rec.new[j]:
                tally.chances += 1
                true_xy, _ = anchors[j].positions(rec.poses, rec.geometry.camera)
                error = float(np.linalg.norm(pos[j] - true_xy[0]))
                tally.track.append(error)
                if error <= CONTINUE_PX:
                    tally.continued += 1
                    tally.run[j] += 1
                    continue
            elif anchors[j] is not None:
                tally.chances += 1  # dropped and resampled: the point was not continued
            tally.close_run(j)
            anchors[j] = SurfacePoints.attach(rec.geometry, rec.poses, pos[j : j + 1])
            tally.run[j] = 1
    for j in range(k):
        tally.close_run(j)
    return tally


def clip_records(
    records: list[Step],
    first_frame: np.ndarray,
    config: AtomicConfig,
    clip_len: int,
    seed: int,
    masks: bool,
) -> tuple[list[Step], float]:
    """The same steps with tokens from bidirectional clip tracking of the rendered frames, in
    clips of ``clip_len`` frames, with the motion foreground (as ``drp extract`` sees videos)
    or, with ``masks``, the simulator's."""
    ext = AtomicActionExtractor(config)
    frames = [first_frame] + [r.frame for r in records]
    robots = [r.robot for r in records] + [records[-1].robot]  # the last frame's: approximate
    out: list[Step] = []
    start, seconds = 0, 0.0
    while start < len(records):
        stop = min(start + clip_len - 1, len(records))
        for t in range(start + 1, stop):
            if records[t].first:  # an episode boundary ends the clip
                stop = t
                break
        clip = np.stack(frames[start : stop + 1])
        fg = np.stack(robots[start : stop + 1]) if masks else None
        begin = time.perf_counter()
        tracks, forward = clip_tracks(clip, fg, ext, seed)
        tokens = tokens_from_tracks(tracks, forward, ext)
        seconds += time.perf_counter() - begin
        for i, rec in enumerate(records[start:stop]):
            ids = tracks.point_ids
            new = (ids[i] != ids[i - 1]) if i > 0 else np.ones(len(ids[i]), bool)
            step_tokens = {key: tokens[key][i + 1] for key in rec.tokens}
            out.append(dataclasses.replace(rec, tokens=step_tokens, new=new, first=i == 0))
        start = stop
    return out, seconds


def measure(env_id: str, variant: str, steps: int, seed: int, noise: float) -> dict[str, float]:
    """Figures of ``variant`` on ``env_id`` against the simulator's ground truth."""
    if variant.startswith("clip"):
        records, first_frame, _, config = run_env(env_id, "default", steps, seed, noise)
        config = dataclasses.replace(config, **VARIANTS[variant])
        records, seconds = clip_records(
            records, first_frame, config, CLIP_FRAMES, seed, masks=variant.endswith("+fg")
        )
        tally = evaluate(records, config)
    else:
        records, _, seconds, config = run_env(env_id, variant, steps, seed, noise)
        tally = evaluate(records, config)
    tally.seconds = seconds
    return tally.row()


def corpus_persistence(
    data: str, window: int, config: AtomicConfig, seed: int, limit: int | None
) -> dict[str, float]:
    """Share of (slot, window) pairs in which a slot keeps one point through ``window``
    consecutive frames, over every window of every video of a corpus: bidirectional clip
    tracking (``drp extract``) and the step-by-step extractor."""
    from drp_models.data.corpora import discover, load_frames
    from drp_models.data.extract import video_seed

    records = sorted(discover(data), key=lambda r: r.id)[:limit]
    kept = {"bidirectional": [0, 0], "online": [0, 0]}
    seconds = {"bidirectional": 0.0, "online": 0.0}
    frames_seen = 0
    for record in records:
        frames = load_frames(record, image_size=config.image_size)
        if len(frames) < window:
            continue
        frames_seen += len(frames)
        vseed = video_seed(seed, record.id)
        begin = time.perf_counter()
        tracks, _ = clip_tracks(frames, None, AtomicActionExtractor(config), vseed)
        seconds["bidirectional"] += time.perf_counter() - begin
        ids_by = {"bidirectional": tracks.point_ids}
        online = AtomicActionExtractor(dataclasses.replace(config, clip_tracking="online"))
        begin = time.perf_counter()
        online.reset(frames[0], seed=vseed)
        ids = np.full((len(frames), config.num_points), -1, np.int64)
        counter = np.arange(config.num_points, dtype=np.int64)
        for t in range(1, len(frames)):
            tokens = online.step(frames[t])
            counter = np.where(online.tracker.resampled, counter + config.num_points, counter)
            ids[t - 1] = np.where(tokens["atomic_mask"] > 0, counter, -1)
        seconds["online"] += time.perf_counter() - begin
        ids_by["online"] = ids[:-1]  # the last frame has no outgoing step
        for name, ids in ids_by.items():
            for t0 in range(len(ids) - window + 1):
                part = ids[t0 : t0 + window]
                same = (part >= 0).all(axis=0) & (part == part[0]).all(axis=0)
                kept[name][0] += int(same.sum())
                kept[name][1] += part.shape[1]
    return {
        name: (a / b if b else float("nan"), 1000 * seconds[name] / max(frames_seen, 1))
        for name, (a, b) in kept.items()
    } | {"videos": len(records), "frames": frames_seen}


FLOW_SIZES = (64, 128, 256)


def _dis(preset: str, refinement: int | None, stride: int | None) -> Callable:
    import cv2

    presets = {"medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST}
    dis = cv2.DISOpticalFlow_create(presets[preset])
    if refinement is not None:
        dis.setVariationalRefinementIterations(refinement)
    if stride is not None:
        dis.setPatchStride(stride)
    return lambda a, b: dis.calc(a, b, None)


def _farneback(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 9, 3, 5, 1.1, 0)


def _contrib(name: str) -> Callable:
    """A dense flow of OpenCV's contrib module (``opencv-contrib-python-headless``, which
    replaces ``opencv-python-headless``: not a dependency of the project)."""
    import cv2

    make = {"TV-L1": cv2.optflow.createOptFlow_DualTVL1,
            "DeepFlow": cv2.optflow.createOptFlow_DeepFlow,
            "PCAFlow": cv2.optflow.createOptFlow_PCAFlow}[name]
    method = make()
    return lambda a, b: method.calc(a, b, None)


FLOW_METHODS: dict[str, Callable[[], Callable]] = {
    "DIS medium, refinement 0, stride 4 (default)": lambda: _dis("medium", 0, 4),
    "DIS medium (stock)": lambda: _dis("medium", None, None),
    "DIS fast (stock)": lambda: _dis("fast", None, None),
    "Farneback": lambda: _farneback,
}
# (dense RLOF is left out: on these frames it ended the process with SIGSEGV)
CONTRIB_FLOWS = ("TV-L1", "DeepFlow", "PCAFlow")


def flow_methods() -> dict[str, Callable[[], Callable]]:
    """The flows the study can run here: the contrib ones only where ``cv2.optflow`` exists."""
    import cv2

    methods = dict(FLOW_METHODS)
    if hasattr(cv2, "optflow"):
        methods.update({name: (lambda n=name: _contrib(n)) for name in CONTRIB_FLOWS})
    return methods


def _render_large(backend, size: int, cache: dict) -> np.ndarray:
    """The current state rendered at ``size`` from the backend's camera, oriented as its frames
    (a separate renderer without shadows or anti-aliasing, as the backends draw)."""
    import mujoco

    option = None
    if hasattr(backend, "physics"):
        physics = backend.physics
        model, data, camera, flip = physics.model.ptr, physics.data.ptr, backend.camera_id, False
    else:  # Meta-World: its own scene option (the moving geoms' group) and no reflection
        model, data, camera, flip = backend.model, backend.data, backend._renderer.camera_id, True
        option = backend._renderer._option
    renderer = cache.get(size)
    if renderer is None:
        renderer = cache[size] = mujoco.Renderer(model, size, size)
        if option is not None:
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    renderer.update_scene(data, camera, scene_option=option)
    image = renderer.render()
    return np.ascontiguousarray(np.flipud(image) if flip else image)


def flow_study(
    env_id: str, steps: int, seed: int, noise: float, methods: list[str] | None = None,
    sizes: tuple[int, ...] = FLOW_SIZES,
) -> list[tuple[str, dict]]:
    """Dense flow alone against the exact flow, over the robot's pixels of o_{t-1}: each method
    on the 64 x 64 frames and on frames rendered larger (flow averaged back to 64 x 64), with
    and without the background blanked. ``methods``: names of :func:`flow_methods` (all of
    them if None)."""
    import cv2

    available = flow_methods()
    unknown = sorted(set(methods or ()) - set(available))
    if unknown:
        raise ValueError(f"flow methods {unknown} are not available here: {sorted(available)}")
    env = gym.make(env_id)
    base, cache = env.unwrapped, {}
    try:
        sim = base.backend
        act = _policy(env, seed, noise)
        obs, info = env.reset(seed=seed)
        frames = {64: [obs["pixels"]]}
        larger = [size for size in sizes if size != 64]
        for size in larger:
            frames[size] = [_render_large(sim, size, cache)]
        masks, flows = [base.foreground.copy()], []
        geometry, poses = sim.scene_geometry(), sim.body_poses()
        for _ in range(steps):
            obs, _, terminated, truncated, info = env.step(act(info))
            next_poses = sim.body_poses()
            flows.append(exact_flow(geometry, poses, next_poses, sim.camera_view()))
            frames[64].append(obs["pixels"])
            for size in larger:
                frames[size].append(_render_large(sim, size, cache))
            masks.append(base.foreground.copy())
            geometry, poses = sim.scene_geometry(), next_poses
            if terminated or truncated:
                break
    finally:
        for renderer in cache.values():
            renderer.close()
        env.close()
    gray = {size: [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in fs] for size, fs in frames.items()}
    zero = float(np.median(np.concatenate(
        [np.linalg.norm(f, axis=-1)[m] for f, m in zip(flows, masks, strict=False)]
    )))
    rows = [("zero flow", {"epe": zero, "ratio": 1.0, "ms": 0.0})]
    for name, make in available.items():
        if methods is not None and name not in methods:
            continue
        for size in sizes:
            for blank in (False, True):
                epe, ms = _score_flow(make(), gray[size], masks, flows, size, blank)
                label = f"{name} at {size}" + (", background blanked" if blank else "")
                rows.append((label, {"epe": epe, "ratio": epe / max(zero, 1e-9), "ms": ms}))
    return rows


def _score_flow(
    method: Callable, gray: list, masks: list, flows: list, size: int, blank: bool
) -> tuple[float, float]:
    """Median end-point error over the robot's pixels and ms a pair of one flow method."""
    import cv2

    kernel = np.ones((3, 3), np.uint8)
    errors, seconds = [], 0.0
    for t, truth in enumerate(flows):
        a, b = gray[t], gray[t + 1]
        if blank:
            keep = [
                cv2.resize(cv2.dilate(m.astype(np.uint8), kernel), (size, size),
                           interpolation=cv2.INTER_NEAREST)
                for m in masks[t : t + 2]
            ]
            a, b = a * keep[0], b * keep[1]
        begin = time.perf_counter()
        flow = method(a, b)
        seconds += time.perf_counter() - begin
        if size != 64:
            flow = cv2.resize(flow, (64, 64), interpolation=cv2.INTER_AREA) * (64 / size)
        errors.append(np.linalg.norm(flow - truth, axis=-1)[masks[t]])
    return float(np.median(np.concatenate(errors))), 1000 * seconds / len(flows)


COLUMNS = (
    ("centre", "{centre:.2f}/{centre_zero:.2f}", 11),
    ("ratio", "{ratio:.2f}", 6),
    ("robot", "{robot:.2f}/{robot_zero:.2f}", 11),
    ("track", "{track:.2f}", 6),
    ("persist", "{persist:.1f}", 7),
    ("cont", "{cont:.0%}", 5),
    ("valid", "{valid:.0%}", 5),
    ("cover", "{cover:.0%}", 5),
    ("ms", "{ms:.2f}", 5),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(drp_envs.ENV_IDS), help="env ids")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS),
                        choices=[*VARIANTS, *RENDERED_VARIANTS],
                        help=f"default: all but {', '.join(RENDERED_VARIANTS)} (flow on frames "
                             "rendered larger; deepflow needs opencv-contrib-python-headless)")
    parser.add_argument("--steps", type=int, default=150, help="steps per env and variant")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.1, help="Meta-World action noise")
    parser.add_argument("--corpus", default=None,
                        help="also: slot persistence of drp extract over this video corpus")
    parser.add_argument("--window", type=int, default=25, help="window length for --corpus")
    parser.add_argument("--limit", type=int, default=None, help="first N videos of --corpus")
    parser.add_argument("--flow-study", nargs="*", default=None, metavar="ENV",
                        help="also: flow methods alone, on 64 x 64 frames and on frames rendered "
                             "larger, on these envs (no ENV: WalkerRun, DrawerOpen)")
    parser.add_argument("--flow-methods", nargs="+", default=None, metavar="NAME",
                        help="--flow-study: only these methods (the contrib ones, TV-L1, "
                             "DeepFlow, PCAFlow, need opencv-contrib-python-headless)")
    parser.add_argument("--flow-sizes", nargs="+", type=int, default=list(FLOW_SIZES),
                        choices=list(FLOW_SIZES), help="--flow-study: render sizes")
    args = parser.parse_args(argv)
    unknown = [e for e in args.envs if e not in drp_envs.ENV_IDS]
    if unknown or args.steps < 2:
        parser.error(f"--envs must be among {drp_envs.ENV_IDS}; --steps >= 2")
    header = f"{'env':30s} {'variant':22s} " + " ".join(f"{n:>{w}s}" for n, _, w in COLUMNS)
    print(header)
    for env_id in args.envs if args.variants else []:
        for variant in args.variants:
            row = measure(env_id, variant, args.steps, args.seed, args.noise)
            cells = " ".join(f"{f.format(**row):>{w}s}" for _, f, w in COLUMNS)
            print(f"{env_id:30s} {variant:22s} {cells}", flush=True)
    print(
        f"\n(centre, robot: median end-point error, estimate/zero flow, px; track: median px; "
        f"persist: mean steps; {args.steps} steps from seed {args.seed}; {os.cpu_count()} CPUs)"
    )
    extra = []
    if args.flow_study is not None:
        study = args.flow_study or ["DRP/WalkerRun-v0", "DRP/DrawerOpen-v0"]
        for env_id in study:
            print(f"\n{env_id}: dense flow alone over the robot's pixels, {args.steps} steps "
                  "(median end-point error px, ratio to zero flow, ms a pair)")
            rows = flow_study(env_id, args.steps, args.seed, args.noise, args.flow_methods,
                              tuple(args.flow_sizes))
            for label, row in rows:
                print(f"  {label:70s} {row['epe']:6.3f} {row['ratio']:6.2f} {row['ms']:7.2f}",
                      flush=True)
        extra += ["--flow-study", *study, "--flow-sizes", *map(str, args.flow_sizes)]
        extra += ["--flow-methods", *args.flow_methods] if args.flow_methods else []
    if args.corpus:
        result = corpus_persistence(args.corpus, args.window, AtomicConfig(), args.seed,
                                    args.limit)
        print(f"\n{args.corpus}: {result['videos']} videos, {result['frames']} frames; slots "
              f"keeping one point through a whole {args.window}-frame window:")
        for name in ("bidirectional", "online"):
            share, ms = result[name]
            print(f"  {name:14s} {share:6.1%}   ({ms:.2f} ms a frame)")
        ok = result["bidirectional"][0] >= 0.75
        print(f"{'PASS' if ok else 'FAIL'}  drp extract (bidirectional) >= 75%: "
              f"{result['bidirectional'][0]:.1%}")
        extra += ["--corpus", args.corpus, "--window", str(args.window)]
        extra += ["--limit", str(args.limit)] if args.limit else []
    command = shlex.join(
        ["--envs", *args.envs, "--variants", *args.variants, "--steps", str(args.steps),
         "--seed", str(args.seed), "--noise", str(args.noise), *extra]
    )
    print(f"reproduce: MUJOCO_GL={os.environ['MUJOCO_GL']} python benchmarks/atomic_accuracy.py "
          f"{command}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
