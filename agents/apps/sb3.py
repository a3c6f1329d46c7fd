"""A stable-baselines3 features extractor built from the pre-trained DRP models.

``DRPFeaturesExtractor`` turns a DRP Dict observation into one feature vector:

    features = [ ConvEncoder(o_t) , a^agg_t ]

- the image embedding of the current frame from the pre-trained latent dynamics model's
  ``ConvEncoder`` (``model.dynamics.encoder``);
- a^agg of the current frame's atomic tokens: the DAE run on a clip of length T=1 (its [MAT]
  output), i.e. the aggregated motion u_{t-1} -> o_t carried by this observation.

SB3 policies are stateless (one observation in, one action out), so the RSSM and its history are
not used: there is no recurrent latent state here, only per-frame features. With ``freeze=True``
(default) the pre-trained parts stay in eval mode without gradients, and only the SB3 heads
learn. Each extractor holds its own copy of the pre-trained parts, because SB3 soft-updates target
networks parameter by parameter (a shared module would be updated in place against itself).

Usage::

    from stable_baselines3 import SAC
    policy_kwargs = dict(features_extractor_class=DRPFeaturesExtractor,
                         features_extractor_kwargs=dict(pretrained="path/to/pretrained"))
    SAC("MultiInputPolicy", gym.make("DRP/Reach-v0"), policy_kwargs=policy_kwargs)

SB3 transposes image observations to channels-first and, by default, scales them to [0, 1]
(``normalize_images=True``); the extractor accepts both layouts and undoes that scaling into the
Table 5 range [-0.5, 0.5]. Pass ``normalized_images=False`` if the policy uses
``normalize_images=False`` (pixels then arrive as 0..255).
"""

from __future__ import annotations

import copy
from pathlib import Path

import gymnasium
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import Tensor, nn

from drp_envs.atomic import ATOMIC_KEYS, TokenSpec
from drp_models.model import DRPModel
from drp_models.pretrained import load_pretrained


class DRPFeaturesExtractor(BaseFeaturesExtractor):
    """Pre-trained image embedding + per-frame a^agg for SB3 ``MultiInputPolicy`` policies.

    Args:
        observation_space: the env's Dict space (as SB3 passes it: pixels possibly transposed).
        pretrained: a pre-trained folder / shipped name (``load_pretrained``) or a ``DRPModel``.
        freeze: keep the pre-trained parts fixed (no gradients, eval mode).
        use_agg: include a^agg (default: when the model's action source is the DAE's [MAT]).
        normalized_images: whether SB3 scaled pixels to [0, 1] (its default).
    """

    def __init__(
        self,
        observation_space: gymnasium.spaces.Dict,
        pretrained: str | Path | DRPModel,
        freeze: bool = True,
        use_agg: bool | None = None,
        normalized_images: bool = True,
    ) -> None:
        if isinstance(pretrained, DRPModel):
            model = pretrained
        elif isinstance(pretrained, str | Path):
            model = load_pretrained(pretrained, component="all", device="cpu")
        else:
            raise ValueError(
                f"pretrained must be a path, a shipped name or a DRPModel, got "
                f"{type(pretrained).__name__}"
            )
        cfg = model.config
        if use_agg is None:
            use_agg = cfg.action_source == "mat"
        size, channels = cfg.image.image_size, cfg.image.channels
        _check_space(observation_space, cfg, use_agg)
        embed_dim = model.dynamics.encoder.embed_dim
        agg_dim = cfg.dae.dim if use_agg else 0
        super().__init__(observation_space, features_dim=embed_dim + agg_dim)
        self.image_encoder = copy.deepcopy(model.dynamics.encoder).float()
        self.dae = copy.deepcopy(model.mae.encoder).float() if use_agg else None
        self.freeze = freeze
        self.use_agg = use_agg
        self.normalized_images = normalized_images
        self._image_shape = (size, size, channels)
        if freeze:
            for module in self._pretrained_modules():
                module.requires_grad_(False)
                module.eval()

    def _pretrained_modules(self) -> list[nn.Module]:
        return [m for m in (self.image_encoder, self.dae) if m is not None]

    def train(self, mode: bool = True) -> DRPFeaturesExtractor:
        """Like ``nn.Module.train``, but frozen pre-trained parts stay in eval mode."""
        super().train(mode)
        if self.freeze:
            for module in self._pretrained_modules():
                module.eval()
        return self

    def _pixels(self, pixels: Tensor) -> Tensor:
        """SB3's pixels (channels first or last, [0, 1] or 0..255) -> [B, H, W, C], [-0.5, 0.5]."""
        if tuple(pixels.shape[1:]) != self._image_shape:
            pixels = pixels.permute(0, 2, 3, 1)  # SB3's VecTransposeImage layout
        pixels = pixels.float()
        if not self.normalized_images:
            pixels = pixels / 255.0
        return pixels - 0.5  # Table 5: rescale [0, 1] to [-0.5, 0.5]

    def _features(self, observations: dict[str, Tensor]) -> Tensor:
        parts = [self.image_encoder(self._pixels(observations["pixels"]))]
        if self.dae is not None:
            flow, coords, mask = (observations[k].float()[:, None] for k in ATOMIC_KEYS)
            # a^agg of a T=1 clip
            parts.append(self.dae(flow, coords, mask > 0.5, tokens=False).mat[:, 0])
        return torch.cat(parts, dim=-1)

    def forward(self, observations: dict[str, Tensor]) -> Tensor:
        """Batch of SB3 observations -> features [B, features_dim]."""
        if self.freeze:
            with torch.no_grad():
                return self._features(observations)
        return self._features(observations)


def _check_space(space: gymnasium.spaces.Dict, cfg, use_agg: bool) -> None:
    """ValueError unless ``space`` holds what the pre-trained model reads, at its sizes."""
    if not isinstance(space, gymnasium.spaces.Dict) or "pixels" not in space.spaces:
        raise ValueError(f"expected a Dict observation space with 'pixels' (DRP envs), got {space}")
    s, c = cfg.image.image_size, cfg.image.channels
    shape = tuple(space["pixels"].shape)
    if shape not in ((s, s, c), (c, s, s)):
        raise ValueError(f"pixels have shape {shape}, the pre-trained encoder expects {(s, s, c)}")
    if use_agg:
        TokenSpec.from_model(cfg).check_space(space, "the observation space", "a^agg of the "
                                              "pre-trained DAE", pixels=False)
