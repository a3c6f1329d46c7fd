"""Recompose stage: the latent dynamics model of Eq. 6, an RSSM whose action is a^agg.

q(z_t | z_{t-1}, a^agg_{t-1}, o_t) and p(z_t | z_{t-1}, a^agg_{t-1}) come from the RSSM, the image
likelihood p(o_t | z_t) from a conv decoder with a unit-variance Gaussian. Index t of ``a_agg``
holds a^agg_{t-1} (the motion that produced frame t, see the data contract), so it is passed to
the RSSM unchanged as action[:, t]. With ``action_source="none"`` the model is action-free (the
IPV baseline) and takes ``None``. L_dyn is averaged (not summed) over batch and time.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from drp_models.config import ModelConfig
from drp_models.context import ContextDecoder, ContextEncoder
from drp_models.networks import ConvDecoder, ConvEncoder, image_nll
from drp_models.rssm import RSSM, RSSMState


def select_frames(x: Tensor, index: Tensor) -> Tensor:
    """``x`` [B, T, ...] at the time indices ``index`` long [B, k] of each row -> [B, k, ...]."""
    rows = torch.arange(x.shape[0], device=x.device)[:, None]
    return x[rows, index]


def sample_frames(batch: int, steps: int, fraction: float, generator: torch.Generator | None,
                  device: torch.device | str) -> Tensor | None:
    """Random time indices [B, k] (k = ceil(fraction * T), distinct, sorted) of each of
    ``batch`` sequences, or None when ``fraction >= 1`` (every frame)."""
    if fraction >= 1.0:
        return None
    if fraction <= 0.0:
        raise ValueError(f"the decoded fraction of frames must be in (0, 1], got {fraction}")
    k = max(1, math.ceil(fraction * steps))
    gen_device = generator.device if generator is not None else torch.device(device)
    noise = torch.rand(batch, steps, generator=generator, device=gen_device)
    return noise.argsort(dim=1)[:, :k].sort(dim=1).values.to(device)


def sample_rows(batch: int, fraction: float, generator: torch.Generator | None,
                device: torch.device | str) -> Tensor | None:
    """ceil(fraction * batch) distinct random row indices (sorted), or None when
    ``fraction >= 1`` (every row)."""
    if fraction >= 1.0:
        return None
    return sample_frames(1, batch, fraction, generator, device)[0]


class LatentDynamicsModel(nn.Module):
    """Conv encoder + RSSM (action = a^agg, or none) + conv decoder; :meth:`loss` is L_dyn.

    With ``ModelConfig.context`` (IPV's pre-training) the decoder is a context decoder that also
    reads one random frame of each clip through ``context_encoder`` (None otherwise)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = ConvEncoder(cfg.image)
        self.rssm = RSSM(cfg.rssm, self.encoder.embed_dim, cfg.action_dim)
        self.context_encoder: ContextEncoder | None = None
        if cfg.context:
            self.context_encoder = ContextEncoder(cfg.image)
            self.decoder: nn.Module = ContextDecoder(self.rssm.feature_dim, cfg.image,
                                                     cfg.context_heads, cfg.context_drop)
        else:
            self.decoder = ConvDecoder(self.rssm.feature_dim, cfg.image)

    def decode(self, feat: Tensor, pixels: Tensor | None = None) -> Tensor:
        """Image means [B, T', H, W, 3] of features ``feat`` [B, T', F]; a context model reads
        a random frame of each clip of ``pixels`` [B, T, H, W, 3] (the first when not
        training)."""
        if self.context_encoder is None:
            return self.decoder(feat)
        if pixels is None:
            raise ValueError("a context decoder needs the clip's pixels to pick its context")
        b, t = pixels.shape[:2]
        rows = torch.arange(b, device=pixels.device)
        pick = (torch.randint(0, t, (b,), device=pixels.device) if self.training
                else torch.zeros(b, dtype=torch.long, device=pixels.device))
        return self.decoder(feat, self.context_encoder(pixels[rows, pick]))

    def _check(self, pixels: Tensor, a_agg: Tensor | None, is_first: Tensor) -> None:
        if pixels.dim() != 5:
            raise ValueError(f"pixels must be [B, T, H, W, C], got {tuple(pixels.shape)}")
        b, t = pixels.shape[:2]
        if tuple(is_first.shape) != (b, t):
            raise ValueError(f"is_first must be [{b}, {t}], got {tuple(is_first.shape)}")
        if self.cfg.action_source == "none":
            if a_agg is not None:
                raise ValueError('action_source="none" (action-free model) takes a_agg=None')
            return
        if a_agg is None:
            raise ValueError('action_source="mat" needs a_agg [B, T, dim], got None')
        if a_agg.dim() != 3 or a_agg.shape[0] != b or a_agg.shape[2] != self.cfg.action_dim:
            raise ValueError(
                f"a_agg must be [{b}, T, {self.cfg.action_dim}], got {tuple(a_agg.shape)}"
            )

    def observe(
        self,
        pixels: Tensor,
        a_agg: Tensor | None,
        is_first: Tensor,
        state: RSSMState | None = None,
        embed: Tensor | None = None,
    ) -> tuple[RSSMState, RSSMState]:
        """Filter a clip: pixels [B, T, H, W, 3], a_agg [B, T, dim] or None, is_first [B, T].

        ``embed``: the encoder's output for ``pixels`` when the caller has it already.
        Returns (posterior, prior) states [B, T, ...].
        """
        self._check(pixels, a_agg, is_first)
        if a_agg is not None and a_agg.shape[1] != pixels.shape[1]:
            raise ValueError(
                f"a_agg has T={a_agg.shape[1]} steps but pixels have T={pixels.shape[1]}"
            )
        if embed is None:
            embed = self.encoder(pixels)
        return self.rssm.observe(embed, a_agg, is_first, state)

    def loss(
        self,
        pixels: Tensor,
        a_agg: Tensor | None,
        is_first: Tensor,
        embed: Tensor | None = None,
        decode: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, float], RSSMState]:
        """L_dyn (Eq. 6): -ln p(o_t | z_t) + beta_z * KL-balanced L_z; returns the posterior too.

        ``decode``: optional long [B, k] time indices; the image term is then the mean over
        those k frames of each clip only (an unbiased estimate of the mean over all T, for
        k / T of the decoder's cost). ``embed``: see :meth:`observe`."""
        post, prior = self.observe(pixels, a_agg, is_first, embed=embed)
        feat, target = self.rssm.feature(post), pixels
        if decode is not None:
            feat, target = select_frames(feat, decode), select_frames(pixels, decode)
        recon = self.decode(feat, pixels)
        nll = image_nll(recon, target)
        kl_loss, kl = self.rssm.kl_loss(post, prior)
        loss = nll + self.cfg.kl_weight * kl_loss
        metrics = {
            "dyn_loss": loss.item(),
            "image_nll": nll.item(),
            "kl": kl.item(),
            "kl_loss": kl_loss.item(),
        }
        return loss, metrics, post

    @torch.no_grad()
    def imagine_open_loop(
        self,
        pixels_context: Tensor,
        a_agg: Tensor | None,
        is_first: Tensor,
        context_steps: int,
        horizon: int | None = None,
    ) -> Tensor:
        """Open-loop video prediction (Fig. 15).

        The first ``context_steps`` frames of ``pixels_context`` are filtered with the posterior;
        then the prior rolls forward with a^agg of the remaining steps (a_agg [B, T, dim], T >
        context_steps), or ``horizon`` steps for an action-free model. Returns the predicted
        frames [B, T - context_steps (or horizon), H, W, 3] as floats in the [-0.5, 0.5] scale
        (``networks.postprocess`` makes uint8).
        """
        if context_steps < 1 or pixels_context.shape[1] < context_steps:
            raise ValueError(
                f"context_steps must be in [1, {pixels_context.shape[1]}], got {context_steps}"
            )
        ctx = pixels_context[:, :context_steps]
        first = is_first[:, :context_steps]
        if a_agg is None:
            if horizon is None or horizon < 1:
                raise ValueError("an action-free open-loop rollout needs horizon >= 1")
            post, _ = self.observe(ctx, None, first)
            future = None
        else:
            if a_agg.shape[1] <= context_steps:
                raise ValueError(
                    f"a_agg must cover more than context_steps={context_steps} steps, got "
                    f"T={a_agg.shape[1]}"
                )
            post, _ = self.observe(ctx, a_agg[:, :context_steps], first)
            future = a_agg[:, context_steps:]
        last = post.index((slice(None), -1))
        prior = self.rssm.imagine(last, future, horizon)
        return self.decode(self.rssm.feature(prior), ctx)
