"""The token contract: the arrays that carry atomic actions, their shapes, and who checks them.

One :class:`TokenSpec` says what an observation (or a clip of them) holds:

=================  =========================  ===============================================
key                dtype, shape (one frame)   meaning
=================  =========================  ===============================================
``pixels``         uint8 [S, S, 3]            the frame o_t
``atomic_flow``    float32 [K, P, P, 2]       flow o_{t-1} -> o_t around each point, in pixels
``atomic_coords``  float32 [K, 2]             (x, y) of each point in o_{t-1}, in [0, 1]
``atomic_mask``    float32 [K]                1 where the point is valid, else 0
=================  =========================  ===============================================

K is the number of tokens per frame: the tracked points in ``"local"`` mode, and 1 in
``"global"`` mode (the paper's Global Flow ablation: one token, the whole flow field resized to
P x P). That is the one meaning of K everywhere: in an environment's spaces, in a shard, and in a
DAE config (``DAEConfig.num_points`` is 1 under ``global_flow``). In global mode the extractor
tracks no points, so the number of points it would track does not apply.

A clip or a batch carries the same arrays with leading axes (``lead``: [T], [B, T]). Once the
arrays are torch tensors, the mask is bool (``True`` where valid): the replay and the clip
sampler hand it over that way, and the models read it as given.

The spec is checked where data enters: when an environment is built (its spaces come from the
spec), when a pre-trained model meets an environment or a cache (:meth:`TokenSpec.differences`,
:meth:`TokenSpec.check_space`), and when a shard is read (:meth:`TokenSpec.check_arrays`); never
inside a training update.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drp_envs.image_size import check_image_size

if TYPE_CHECKING:
    from gymnasium import spaces

    from drp_envs.atomic.config import AtomicConfig

PIXELS_KEY = "pixels"
ATOMIC_KEYS: tuple[str, ...] = ("atomic_flow", "atomic_coords", "atomic_mask")
FRAME_KEYS: tuple[str, ...] = (PIXELS_KEY, *ATOMIC_KEYS)
MODES: tuple[str, ...] = ("local", "global")
# dtype of each key in an observation (the environments' spaces)
OBSERVATION_DTYPES: dict[str, type] = {
    "pixels": np.uint8,
    "atomic_flow": np.float32,
    "atomic_coords": np.float32,
    "atomic_mask": np.float32,
}
_GLOBAL_HINT = " (global mode: one token per frame, the whole flow field resized to P x P)"


def _check_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"TokenSpec.{name} must be an int >= 1, got {value!r}")


@dataclass(frozen=True)
class TokenSpec:
    """K, P, image size and mode of the atomic-action tokens (see the module docstring).

    Attributes:
        tokens_per_frame: K, tokens per frame (1 in global mode).
        patch_size: P, side of each square flow patch.
        image_size: side of the square frames.
        mode: ``"local"`` or ``"global"``.
    """

    tokens_per_frame: int = 16
    patch_size: int = 16
    image_size: int = 64
    mode: str = "local"

    def __post_init__(self) -> None:
        _check_positive("tokens_per_frame", self.tokens_per_frame)
        _check_positive("patch_size", self.patch_size)
        check_image_size(self.image_size, "TokenSpec.image_size")
        if self.mode not in MODES:
            raise ValueError(f"TokenSpec.mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "global" and self.tokens_per_frame != 1:
            raise ValueError(f"TokenSpec in global mode has 1 token per frame, got "
                             f"{self.tokens_per_frame}")

    # ----------------------------------------------------------------------------- building
    @classmethod
    def from_atomic(cls, config: AtomicConfig) -> TokenSpec:
        """The tokens an extractor with ``config`` makes."""
        return cls(config.tokens_per_frame, config.patch_size, config.image_size, config.mode)

    @classmethod
    def from_model(cls, config: Any, image_size: int | None = None) -> TokenSpec:
        """The tokens a model reads: ``config`` is a ``ModelConfig`` (its DAE and image size)
        or a ``DAEConfig`` (then ``image_size``, default 64)."""
        dae = getattr(config, "dae", config)
        if image_size is None:
            image = getattr(config, "image", None)
            image_size = 64 if image is None else image.image_size
        mode = "global" if dae.global_flow else "local"
        return cls(dae.num_points, dae.patch_size, image_size, mode)

    def atomic_config(self, **overrides: Any) -> AtomicConfig:
        """An extractor configuration that makes these tokens (``overrides``: other fields)."""
        from drp_envs.atomic.config import AtomicConfig

        return AtomicConfig(**{**self._make_kwargs(mode_key="mode"), **overrides})

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of a DRP environment (``gymnasium.make``) that emits these tokens."""
        return self._make_kwargs(mode_key="atomic_mode")

    def _make_kwargs(self, mode_key: str) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"patch_size": self.patch_size, "image_size": self.image_size,
                                  mode_key: self.mode}
        if self.mode == "local":  # global mode tracks no points
            kwargs["num_points"] = self.tokens_per_frame
        return kwargs

    # ------------------------------------------------------------------------------- shapes
    def shapes(self, lead: tuple[int, ...] = (), pixels: bool = False
               ) -> dict[str, tuple[int, ...]]:
        """Shape of each array (the atomic keys, and ``pixels`` when asked) with ``lead`` axes."""
        k, p, s = self.tokens_per_frame, self.patch_size, self.image_size
        lead = tuple(int(n) for n in lead)
        out = {"pixels": (*lead, s, s, 3)} if pixels else {}
        out.update({"atomic_flow": (*lead, k, p, p, 2), "atomic_coords": (*lead, k, 2),
                    "atomic_mask": (*lead, k)})
        return out

    def empty(self, lead: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
        """All-zero tokens (the reset entry: no previous frame), observation dtypes."""
        return {key: np.zeros(shape, OBSERVATION_DTYPES[key])
                for key, shape in self.shapes(lead).items()}

    def observation_space(self) -> spaces.Dict:
        """The Dict space of an environment that emits frames and these tokens."""
        from gymnasium import spaces

        s = float(self.image_size)
        shapes = self.shapes(pixels=True)
        bounds = {"pixels": (0, 255), "atomic_flow": (-s, s), "atomic_coords": (0.0, 1.0),
                  "atomic_mask": (0.0, 1.0)}
        return spaces.Dict({key: spaces.Box(*bounds[key], shapes[key], OBSERVATION_DTYPES[key])
                            for key in FRAME_KEYS})

    # ------------------------------------------------------------------------------- checks
    def differences(self, other: TokenSpec, names: tuple[str, str] = ("", "")) -> list[str]:
        """What differs between two specs, as ``'patch size: cache 8 vs model 16'`` (``names``
        of self and other before each value)."""
        mine, theirs = (f"{name} " if name else "" for name in names)
        fields = (("tokens per frame", "tokens_per_frame"), ("patch size", "patch_size"),
                  ("image size", "image_size"), ("mode", "mode"))
        return [f"{label}: {mine}{getattr(self, name)!r} vs {theirs}{getattr(other, name)!r}"
                for label, name in fields if getattr(self, name) != getattr(other, name)]

    def check_arrays(self, arrays: dict[str, Any], lead: int = 0, where: str = "",
                     pixels: bool = False) -> None:
        """ValueError naming the first array of ``arrays`` (numpy or torch) that is missing or
        whose shape after ``lead`` leading axes is not this spec's."""
        prefix = f"{where}: " if where else ""
        for key, shape in self.shapes(pixels=pixels).items():
            if key not in arrays:
                raise ValueError(f"{prefix}{key} is missing; expected keys {list(self.shapes())}")
            found = tuple(arrays[key].shape)
            if len(found) != lead + len(shape) or found[lead:] != shape:
                hint = _GLOBAL_HINT if self.mode == "global" else ""
                raise ValueError(f"{prefix}{key} has shape {found}, expected "
                                 f"{('...',) * lead + shape if lead else shape} (K="
                                 f"{self.tokens_per_frame}, P={self.patch_size}, "
                                 f"S={self.image_size}){hint}")

    def check_space(self, space: Any, where: str = "the environment",
                    against: str = "the pre-trained model", pixels: bool = True) -> None:
        """ValueError unless a Dict observation space carries these tokens (and, with
        ``pixels``, frames of this size)."""
        entries = getattr(space, "spaces", None)
        keys = FRAME_KEYS if pixels else ATOMIC_KEYS
        missing = [k for k in keys if not isinstance(entries, dict) or k not in entries]
        if missing:
            raise ValueError(f"{where} lacks {missing}; {against} reads {list(keys)}")
        want = self.shapes(pixels=True)
        found = {key: tuple(entries[key].shape) for key in ("atomic_flow", "pixels")
                 if key in keys}
        if found["atomic_flow"] != want["atomic_flow"] or (
                pixels and found["pixels"][:2] != want["pixels"][:2]):
            emits = " and ".join(f"{key} {shape}" for key, shape in found.items())
            expects = " and ".join(f"{key} {want[key]}" for key in found)
            raise ValueError(f"{where} emits {emits}, {against} expects {expects}")
