"""Sequence replay buffer for Dreamer-style fine-tuning (Table 5: capacity 1e6, segments of T=50).

Each environment index has its own ring of ``capacity // num_envs`` steps, so a sampled sequence
never mixes the steps of two environments. Within one environment a sequence may cross an episode
boundary: the new episode's first step then has ``is_first=True`` (Dreamer style), and the world
model resets its state there. The first step of a sampled sequence may lie inside an episode;
callers start every sequence from the initial state anyway.

Step ``t`` of an environment stores ``o_t``, the action ``a_{t-1}`` that led to it (zeros at a
reset), the reward received on arriving at ``o_t`` (0 at a reset), ``is_first``,
``is_terminal`` and ``episode_step`` (the step's index in its episode, 0 at a reset; counted by
the buffer from ``is_first``).

Memory (K=16, P=16, 64 x 64, 4-dim actions: 20,650 bytes a step, ``bytes_per_transition``;
tests/test_reliability.py holds this figure to the code):

==================  =============================  =========================================
field               stored as                      sampled as
==================  =============================  =========================================
``pixels``          uint8 [H, W, 3]                uint8 [B, T, H, W, 3]
``atomic_flow``     int8 [K, P, P, 2] + float32    float32 [B, T, K, P, P, 2]
                    scale per patch [K]
``atomic_coords``   float16 [K, 2]                 float32 [B, T, K, 2]
``atomic_mask``     bool [K]                       bool [B, T, K]
other Box keys      their dtype (floats: float32)  same
``action``          float32 [A]                    float32 [B, T, A]
``reward``          float32                        float32 [B, T]
``is_first``        bool                           bool [B, T]
``is_terminal``     bool                           bool [B, T]
``episode_step``    int32                          int32 [B, T]
==================  =============================  =========================================

Flow is quantised per patch: ``scale_k = max|u_k| / 127`` and ``q = round(u / scale_k)``, so the
error of any value is at most ``max|u_k| / 254``. Storage is allocated lazily in pages of
``page_size`` steps, so a capacity of 1e6 costs memory only as it fills.

``save`` writes one ``.npz`` file and ``load`` restores the contents, the write positions and the
sampling generator. Uncompressed by default, for speed; ``compress=True`` (zlib) writes about a
third of the bytes at about four times the time (docs/costs.md).
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np

from drp_models.runtime.atomic_write import CorruptFileError, atomic_write

FLOW_KEY = "atomic_flow"
COORDS_KEY = "atomic_coords"
MASK_KEY = "atomic_mask"
_FLOW_LEVELS = 127  # int8 quantisation levels on each side of zero
_FORMAT_VERSION = 1


@dataclass(frozen=True)
class _FieldSpec:
    """How one per-step array is stored."""

    shape: tuple[int, ...]
    dtype: np.dtype


class _PagedArray:
    """A ``[rows, *shape]`` array whose pages of ``page_size`` rows are allocated on first write."""

    def __init__(self, rows: int, spec: _FieldSpec, page_size: int) -> None:
        self.spec = spec
        self.page_size = page_size
        self.pages: list[np.ndarray | None] = [None] * math.ceil(rows / page_size)

    def _page(self, index: int) -> np.ndarray:
        page = self.pages[index]
        if page is None:
            page = np.zeros((self.page_size, *self.spec.shape), self.spec.dtype)
            self.pages[index] = page
        return page

    def write(self, row: int, value: np.ndarray) -> None:
        self._page(row // self.page_size)[row % self.page_size] = value

    def write_rows(self, start: int, values: np.ndarray) -> None:
        """Write consecutive rows from ``start`` (may span pages)."""
        done = 0
        while done < len(values):
            row = start + done
            offset = row % self.page_size
            n = min(self.page_size - offset, len(values) - done)
            self._page(row // self.page_size)[offset : offset + n] = values[done : done + n]
            done += n

    def gather(self, rows: np.ndarray) -> np.ndarray:
        """Rows at integer indices of any shape -> ``[*rows.shape, *shape]``."""
        flat = rows.reshape(-1)
        out = np.empty((flat.size, *self.spec.shape), self.spec.dtype)
        page_ids = flat // self.page_size
        for page_id in np.unique(page_ids):
            where = np.flatnonzero(page_ids == page_id)
            page = self.pages[page_id]
            if page is None:  # never written: reads as zeros
                out[where] = 0
            else:
                out[where] = page[flat[where] - page_id * self.page_size]
        return out.reshape(*rows.shape, *self.spec.shape)

    @property
    def row_nbytes(self) -> int:
        return np.zeros((1, *self.spec.shape), self.spec.dtype).nbytes

    @property
    def allocated_bytes(self) -> int:
        return sum(page.nbytes for page in self.pages if page is not None)


def _space_to_json(space: gymnasium.spaces.Dict) -> dict:
    out = {}
    for key, sub in space.spaces.items():
        if not isinstance(sub, gymnasium.spaces.Box):
            raise ValueError(f"observation key {key!r}: expected a Box space, got {sub}")
        out[key] = {
            "shape": list(sub.shape),
            "dtype": np.dtype(sub.dtype).str,
            "low": float(np.min(sub.low)),
            "high": float(np.max(sub.high)),
        }
    return out


def _space_from_json(spec: dict) -> gymnasium.spaces.Dict:
    return gymnasium.spaces.Dict(
        {
            key: gymnasium.spaces.Box(v["low"], v["high"], tuple(v["shape"]), np.dtype(v["dtype"]))
            for key, v in spec.items()
        }
    )


def quantize_flow(flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow patches ``[..., K, P, P, 2]`` -> (int8 codes, float32 scale per patch ``[..., K]``)."""
    flow = np.asarray(flow, np.float32)
    scale = np.abs(flow).max(axis=(-3, -2, -1)) / _FLOW_LEVELS
    safe = np.where(scale > 0, scale, 1.0)[..., None, None, None]
    codes = np.clip(np.rint(flow / safe), -_FLOW_LEVELS, _FLOW_LEVELS).astype(np.int8)
    return codes, scale.astype(np.float32)


def dequantize_flow(codes, scale):
    """Inverse of :func:`quantize_flow` (up to ``max|u_k| / 254`` per value).

    Works on numpy arrays and on torch tensors (e.g. codes moved to the GPU by a caller of
    ``sample(..., dequantize=False)``, which then copies a quarter of the flow bytes)."""
    if isinstance(codes, np.ndarray):
        return np.multiply(codes, scale[..., None, None, None], dtype=np.float32)
    return codes.to(scale.dtype) * scale[..., None, None, None]


class ReplayBuffer:
    """Per-environment ring buffers of steps, sampled as fixed-length sequences.

    Args:
        capacity: total steps kept over all environments (Table 5: 1e6); each environment index
            keeps the latest ``capacity // num_envs``.
        observation_space: the env's Dict space (Box entries; see the module table).
        action_dim: size of the continuous action vector.
        seq_len: T, length of sampled sequences (Table 5: 50).
        context: steps before each window that :meth:`sample` returns as well (the sampled
            arrays are ``context + seq_len`` long): the history the DAE reads to give a^agg of
            the window's first steps. 0 for none.
        seed: seed of the sampling generator.
        num_envs: number of environment indices that ``add`` accepts.
        page_size: steps per lazily allocated page (default ``min(1024, capacity // num_envs)``).
    """

    def __init__(
        self,
        capacity: int,
        observation_space: gymnasium.spaces.Dict,
        action_dim: int,
        seq_len: int = 50,
        seed: int = 0,
        num_envs: int = 1,
        page_size: int | None = None,
        context: int = 0,
    ) -> None:
        capacity, num_envs, seq_len = int(capacity), int(num_envs), int(seq_len)
        if int(context) < 0:
            raise ValueError(f"context must be >= 0, got {context}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len}")
        if capacity // num_envs < seq_len + int(context):
            raise ValueError(
                f"capacity {capacity} must hold at least context + seq_len = "
                f"{int(context) + seq_len} steps for each of {num_envs} envs"
            )
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        if not isinstance(observation_space, gymnasium.spaces.Dict):
            raise ValueError(f"observation_space must be a gymnasium Dict, got {observation_space}")
        self.capacity = capacity
        self.num_envs = num_envs
        self.seq_len = seq_len
        self.context = int(context)
        self.window = seq_len + self.context  # steps of one sampled array
        self.action_dim = int(action_dim)
        self.seed = int(seed)
        self.observation_space = observation_space
        self.env_capacity = capacity // num_envs
        self.page_size = int(page_size or min(1024, self.env_capacity))
        # Each env's rows start on a page boundary, so no page holds two environments.
        self._env_stride = math.ceil(self.env_capacity / self.page_size) * self.page_size
        self._space_json = _space_to_json(observation_space)
        self._obs_keys = tuple(observation_space.spaces)
        self._fields: dict[str, _PagedArray] = {}
        rows = self._env_stride * num_envs
        for name, spec in self._field_specs().items():
            self._fields[name] = _PagedArray(rows, spec, self.page_size)
        self._pos = np.zeros(num_envs, np.int64)  # next local write index per env
        self._count = np.zeros(num_envs, np.int64)  # steps held per env
        self._episode_step = np.zeros(num_envs, np.int64)  # index of the next step in its episode
        self._rng = np.random.default_rng(seed)

    def _field_specs(self) -> dict[str, _FieldSpec]:
        specs: dict[str, _FieldSpec] = {}
        for key in self._obs_keys:
            shape = tuple(self.observation_space[key].shape)
            dtype = np.dtype(self.observation_space[key].dtype)
            if key == FLOW_KEY:
                specs[key] = _FieldSpec(shape, np.dtype(np.int8))
                specs[key + "_scale"] = _FieldSpec(shape[:-3], np.dtype(np.float32))
            elif key == COORDS_KEY:
                specs[key] = _FieldSpec(shape, np.dtype(np.float16))
            elif key == MASK_KEY:
                specs[key] = _FieldSpec(shape, np.dtype(bool))
            elif np.issubdtype(dtype, np.floating):
                specs[key] = _FieldSpec(shape, np.dtype(np.float32))
            else:
                specs[key] = _FieldSpec(shape, dtype)
        specs["action"] = _FieldSpec((self.action_dim,), np.dtype(np.float32))
        specs["reward"] = _FieldSpec((), np.dtype(np.float32))
        specs["is_first"] = _FieldSpec((), np.dtype(bool))
        specs["is_terminal"] = _FieldSpec((), np.dtype(bool))
        specs["episode_step"] = _FieldSpec((), np.dtype(np.int32))  # 0 at is_first
        return specs

    # ------------------------------------------------------------------ writing
    def add(
        self,
        obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: float,
        is_first: bool,
        is_terminal: bool,
        env_index: int = 0,
    ) -> None:
        """Store one step of environment ``env_index`` (see the module docstring for meaning)."""
        if not 0 <= env_index < self.num_envs:
            raise ValueError(f"env_index must be in [0, {self.num_envs}), got {env_index}")
        missing = [k for k in self._obs_keys if k not in obs]
        if missing:
            raise ValueError(f"observation lacks keys {missing}; expected {list(self._obs_keys)}")
        action = np.asarray(action, np.float32).reshape(-1)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action has shape {action.shape}, expected ({self.action_dim},)")
        row = env_index * self._env_stride + int(self._pos[env_index])
        for key in self._obs_keys:
            value = np.asarray(obs[key])
            expected = self._fields[key].spec.shape
            if value.shape != expected:
                raise ValueError(f"obs[{key!r}] has shape {value.shape}, expected {expected}")
            if key == FLOW_KEY:
                codes, scale = quantize_flow(value)
                self._fields[key].write(row, codes)
                self._fields[key + "_scale"].write(row, scale)
            elif key == MASK_KEY:
                self._fields[key].write(row, value > 0.5)
            else:
                self._fields[key].write(row, value)
        self._fields["action"].write(row, action)
        self._fields["reward"].write(row, np.float32(reward))
        self._fields["is_first"].write(row, bool(is_first))
        self._fields["is_terminal"].write(row, bool(is_terminal))
        step = 0 if is_first else int(self._episode_step[env_index])
        self._fields["episode_step"].write(row, np.int32(step))
        self._episode_step[env_index] = step + 1
        self._pos[env_index] = (self._pos[env_index] + 1) % self.env_capacity
        self._count[env_index] = min(self._count[env_index] + 1, self.env_capacity)

    # ----------------------------------------------------------------- sampling
    def __len__(self) -> int:
        return int(self._count.sum())

    def num_sequences(self) -> int:
        """How many distinct length-T windows can currently be sampled."""
        return int(np.maximum(self._count - self.window + 1, 0).sum())

    def sample(self, batch_size: int, dequantize: bool = True) -> dict[str, np.ndarray]:
        """``batch_size`` sequences of ``context + seq_len`` consecutive steps of one environment.

        Windows are drawn uniformly over all valid windows of all environments. With
        ``dequantize=False``, ``atomic_flow`` stays int8 codes and ``atomic_flow_scale``
        (float32 [B, T, K]) is added: :func:`dequantize_flow` restores the flow (numpy or torch).

        Raises:
            ValueError: if no environment holds ``seq_len`` steps yet.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        valid = np.maximum(self._count - self.window + 1, 0)
        total = int(valid.sum())
        if total == 0:
            raise ValueError(
                f"cannot sample sequences of {self.window} steps: the envs hold "
                f"{self._count.tolist()} steps"
            )
        draws = self._rng.integers(total, size=batch_size)
        ends = np.cumsum(valid)
        env = np.searchsorted(ends, draws, side="right")
        start = draws - (ends[env] - valid[env])  # chronological offset of the window
        full = self._count[env] == self.env_capacity
        oldest = np.where(full, self._pos[env], 0)
        local = (oldest[:, None] + start[:, None] + np.arange(self.window)) % self.env_capacity
        rows = env[:, None] * self._env_stride + local
        return self._read(rows, dequantize)

    def _read(self, rows: np.ndarray, dequantize: bool = True) -> dict[str, np.ndarray]:
        batch: dict[str, np.ndarray] = {}
        for key in self._obs_keys:
            data = self._fields[key].gather(rows)
            if key == FLOW_KEY:
                scale = self._fields[key + "_scale"].gather(rows)
                if dequantize:
                    data = dequantize_flow(data, scale)
                else:
                    batch[key + "_scale"] = scale
            elif key == COORDS_KEY:
                data = data.astype(np.float32)
            batch[key] = data
        for key in ("action", "reward", "is_first", "is_terminal", "episode_step"):
            batch[key] = self._fields[key].gather(rows)
        return batch

    # ------------------------------------------------------------------- memory
    @property
    def bytes_per_transition(self) -> int:
        """Bytes one stored step occupies, summed over the stored arrays."""
        return sum(field.row_nbytes for field in self._fields.values())

    @property
    def allocated_bytes(self) -> int:
        """Bytes of the pages allocated so far."""
        return sum(field.allocated_bytes for field in self._fields.values())

    # ---------------------------------------------------------------- save/load
    def _meta(self) -> dict:
        return {
            "format_version": _FORMAT_VERSION,
            "capacity": self.capacity,
            "num_envs": self.num_envs,
            "seq_len": self.seq_len,
            "context": self.context,
            "episode_step": self._episode_step.tolist(),
            "action_dim": self.action_dim,
            "seed": self.seed,
            "page_size": self.page_size,
            "observation_space": self._space_json,
            "pos": self._pos.tolist(),
            "count": self._count.tolist(),
            "rng_state": self._rng.bit_generator.state,
        }

    def save(self, path: str | Path, compress: bool = False) -> None:
        """Write the buffer to one ``.npz`` file at ``path`` (atomically: `atomic_write`)."""
        path = Path(path)
        arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(self._meta()))}
        pages_per_env = self._env_stride // self.page_size
        for name, field in self._fields.items():
            for page_id, page in enumerate(field.pages):
                if page is None:
                    continue
                env, page_in_env = divmod(page_id, pages_per_env)
                used = int(np.clip(self._count[env] - page_in_env * self.page_size, 0, None))
                used = min(used, self.page_size)
                if used:
                    arrays[f"{name}.p{page_id}"] = page[:used]
        with atomic_write(path) as f:
            (np.savez_compressed if compress else np.savez)(f, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> ReplayBuffer:
        """Restore a buffer written by :meth:`save`; a file cut short or damaged raises
        `CorruptFileError` naming it."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no replay file at {path}")
        try:
            return cls._load(path)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError) as err:
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise CorruptFileError(path, f"replay file cut short or damaged: {first}") from err

    @classmethod
    def _load(cls, path: Path) -> ReplayBuffer:
        with open(path, "rb") as f:
            magic = f.read(4)
        if magic != b"PK\x03\x04":  # every .npz is a zip archive
            raise CorruptFileError(path, "replay file of 0 bytes" if not magic else
                                   "not a replay file: it does not start like an .npz")
        with np.load(path, allow_pickle=False) as data:
            if "meta" not in data:
                raise ValueError(f"{path} is not a replay file written by ReplayBuffer.save")
            meta = json.loads(str(data["meta"]))
            if meta.get("format_version") != _FORMAT_VERSION:
                raise ValueError(f"{path}: unsupported replay format {meta.get('format_version')}")
            buffer = cls(
                meta["capacity"],
                _space_from_json(meta["observation_space"]),
                meta["action_dim"],
                seq_len=meta["seq_len"],
                seed=meta["seed"],
                num_envs=meta["num_envs"],
                page_size=meta["page_size"],
                context=meta.get("context", 0),
            )
            for key in data.files:
                if key == "meta":
                    continue
                name, _, page = key.rpartition(".p")
                values = data[key]
                buffer._fields[name].write_rows(int(page) * buffer.page_size, values)
        buffer._pos = np.asarray(meta["pos"], np.int64)
        buffer._count = np.asarray(meta["count"], np.int64)
        buffer._episode_step = np.asarray(meta.get("episode_step", [0] * buffer.num_envs),
                                          np.int64)
        buffer._rng.bit_generator.state = meta["rng_state"]
        return buffer
