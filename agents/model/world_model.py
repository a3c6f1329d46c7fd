"""The fine-tuning world model: the pre-trained stack (Eq. 7, 8) under the ASDM (Eq. 9).

Stack, bottom up (variant ``drp``):

- the pre-trained DAE gives a^agg from the atomic actions; fine-tuned slowly with L_MAE^ft (Eq. 7,
  learning rate ``dae_lr``);
- the pre-trained latent dynamics model (RSSM over a^agg, with its image encoder/decoder) gives the
  posterior z_t; fine-tuned slowly with L_dyn^ft (Eq. 8, ``dynamics_lr``; its KL included, as
  Eq. 8 has the form of Eq. 6). L_dyn^ft also reaches the DAE through a^agg, so [MAT] learns to
  recompose the local motions for the downstream agent;
- the Action-Specific Dynamics Model (ASDM): an RSSM over the real actions whose observation
  input is Adapter(z_t) (DMCR: concatenated with the pre-trained image embedding), a decoder
  p(o_t | s_t, c) with the IPV context (drp_models/context.py) and a reward head p(r_t | s_t);
  trained with L_action (Eq. 9) at ``model_lr``.

Choices (documented deviations / details the paper leaves open):

- ``z_grad`` (FinetuneConfig) decides what L_action trains. "stack" (the default): its gradient
  also flows through z_t (and the image embedding) into the pre-trained latent dynamics model
  and, through a^agg, the DAE, each stepped at its own slow rate. "detached": z_t enters the
  ASDM detached, so L_action trains the ASDM, Adapter, decoder, context encoder and reward head
  only and the pre-trained stack moves by Eq. 7 and 8 alone. docs/learning.md has the
  measurement that chose the default.
- The reward head is a unit-variance Gaussian: -ln p(r | s) = 0.5 (r - r_hat)^2 + const (IPV /
  DreamerV2). Its target is r_t + lambda * bonus_t, the APV/IPV intrinsic bonus computed on the
  pre-trained posterior features (agents/model/intrinsic.py); variants without a pre-trained model
  (``scratch``) have no bonus.
- Each part has its own Adam (eps 1e-5) and its own gradient-norm clip (100); one backward pass of
  L_MAE^ft + L_dyn^ft + L_action, then every optimizer steps (their parameters are disjoint).
- AMP: bf16 autocast on CUDA; on CPU with ``performance.cpu_bf16_world_model`` where the CPU
  has native bf16 (drp_models.runtime.device.autocast).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from agents.model.adapter import Adapter, MLPProjection
from agents.model.aggregation import (
    BlockWindows,
    episode_blocks,
    sequence_blocks,
    steps_since_first,
)
from agents.model.config import FinetuneConfig
from agents.model.variants import Variant
from drp_envs.atomic import ATOMIC_KEYS
from drp_models.config import ImageConfig
from drp_models.context import ContextDecoder, ContextEncoder
from drp_models.latent_dynamics import sample_frames, sample_rows, select_frames
from drp_models.networks import MLP, ConvEncoder, image_nll
from drp_models.optim import adam
from drp_models.rssm import RSSM, RSSMState
from drp_models.runtime.device import autocast, no_autocast


@dataclass
class FilterState:
    """Recurrent state of the collection filter (Algorithm 2 line 7), per environment.

    z: pre-trained latent state (None for ``scratch``); s: ASDM state; windows: per env, the
    atomic tokens of the current block of the episode (agents/model/aggregation.py), which the DAE
    reads to give a^agg.
    """

    z: RSSMState | None
    s: RSSMState
    windows: BlockWindows | None


def stack_decoder_copy(dynamics: nn.Module, feature_dim: int
                      ) -> tuple[nn.Module, nn.Module | None]:
    """The ASDM's decoder p(o_t | s_t, c) as Algorithm 2 line 1 loads it: a copy of the latent
    dynamics model's image decoder (and of its context encoder, where it was pre-trained with
    IPV's context; a bundle without one gives a decoder without context). The copy is the
    ASDM's own: Eq. 9 trains it, while Eq. 8 goes on training the original on z_t. Where the
    ASDM's feature width differs from the pre-trained RSSM's, the decoder's first linear layer
    (feature -> the first map) is new and every convolution is reused."""
    decoder = copy.deepcopy(dynamics.decoder)
    context_encoder = copy.deepcopy(dynamics.context_encoder)
    if decoder.feature_dim != feature_dim:
        old = decoder.linear
        decoder.linear = nn.Linear(feature_dim, old.out_features, device=old.weight.device)
        decoder.feature_dim = feature_dim
    return decoder, context_encoder


def _identity_bridge(dim: int) -> nn.Module:
    bridge = nn.Identity()
    bridge.out_dim = dim  # type: ignore[attr-defined]
    return bridge


class WorldModel(nn.Module):
    """Pre-trained DAE + latent dynamics model (slowly fine-tuned) under the ASDM.

    Args:
        config: the fine-tuning config.
        variant: which stack to build (agents/model/variants.py).
        action_dim: size of the real action.
        pretrained: the ``DRPModel`` bundle (None for variants without pre-training).
        image_cfg: image config for the decoder / context encoder (the pre-trained one's by
            default).
        device: where everything lives.
        seed: seeds the MAE masking generator.
    """

    def __init__(
        self,
        config: FinetuneConfig,
        variant: Variant,
        action_dim: int,
        pretrained: nn.Module | None = None,
        image_cfg: ImageConfig | None = None,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        super().__init__()
        if variant.has_stack and pretrained is None:
            raise ValueError(f"variant {variant.name!r} needs a DRP model (pre-trained, or "
                             "randomly initialised for no-pre)")
        self.config, self.variant, self.action_dim = config, variant, action_dim
        self.device = torch.device(device)
        self.pretrained = pretrained if variant.has_stack else None
        self.z_grad = variant.z_grad or config.z_grad
        self.updates = 0  # world-model updates so far (the warm-up freeze counts them)
        if image_cfg is None:
            image_cfg = (pretrained.config.image if self.pretrained is not None
                         else ImageConfig(image_size=config.image_size,
                                          cnn_depth=config.cnn_depth))
        # the ASDM's decoder and context encoder use the fine-tuning preset's conv depth
        self.image_cfg = ImageConfig(image_size=image_cfg.image_size, channels=image_cfg.channels,
                                     cnn_depth=config.cnn_depth)

        if variant.uses_dae and config.agg_window > self.pretrained.config.dae.max_steps:
            raise ValueError(f"agg_window ({config.agg_window}) exceeds the DAE's temporal "
                             f"embedding ({self.pretrained.config.dae.max_steps} steps)")
        if self.pretrained is not None:
            if variant.reinit_dynamics:  # "w/o dyn.": same architecture, fresh weights
                self.pretrained.dynamics = type(self.pretrained.dynamics)(self.pretrained.config)
            prssm = self.pretrained.dynamics.rssm
            z_dim = prssm.feature_dim
            if variant.adapter == "adapter":
                self.bridge: nn.Module = Adapter(
                    prssm.cfg.deter, prssm.cfg.stoch, prssm.cfg.classes, config.adapter_dim,
                    config.adapter_group_dim, config.adapter_heads)
            elif variant.adapter == "mlp":
                self.bridge = MLPProjection(z_dim, config.adapter_dim)
            else:
                self.bridge = _identity_bridge(z_dim)
            embed_dim = self.bridge.out_dim
            if config.use_image_embed:
                embed_dim += self.pretrained.dynamics.encoder.embed_dim
            self.encoder = None
        else:
            self.bridge = None
            self.encoder = ConvEncoder(self.image_cfg)
            embed_dim = self.encoder.embed_dim

        self.rssm = RSSM(config.rssm, embed_dim, action_dim)
        if variant.decoder == "pretrained":  # APV / IPV: the pre-trained decoder (and context)
            dynamics = self.pretrained.dynamics
            if dynamics.rssm.feature_dim != self.rssm.feature_dim:
                raise ValueError(
                    f"variant {variant.name!r} decodes the ASDM's feature with the pre-trained "
                    f"decoder, which reads {dynamics.rssm.feature_dim} values; the ASDM's is "
                    f"{self.rssm.feature_dim} (set rssm.deter, rssm.stoch and rssm.classes to "
                    "the model's)")
            self.decoder: nn.Module = dynamics.decoder
            self.context_encoder: nn.Module | None = dynamics.context_encoder
        elif config.decoder_init == "pretrained" and self.pretrained is not None:
            self.decoder, self.context_encoder = stack_decoder_copy(
                self.pretrained.dynamics, self.rssm.feature_dim)
        else:
            self.context_encoder = ContextEncoder(self.image_cfg)
            self.decoder = ContextDecoder(self.rssm.feature_dim, self.image_cfg,
                                          heads=config.context_heads,
                                          context_drop=config.context_drop)
        self.reward = MLP(self.rssm.feature_dim, 1, config.reward_units, config.reward_layers)

        self.intrinsic = None
        if self.pretrained is not None and config.intrinsic_weight > 0:
            from agents.model.intrinsic import IntrinsicBonus

            self.intrinsic = IntrinsicBonus(
                self.pretrained.dynamics.rssm.feature_dim, proj_dim=config.intrinsic_proj_dim,
                k=config.intrinsic_k, queue_size=config.intrinsic_queue,
                avg_window=config.intrinsic_avg_window, seed=seed, device=self.device)
        self.to(self.device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self.optimizers = self._make_optimizers()

    # ------------------------------------------------------------------ parameters / optimizers
    def asdm_parameters(self) -> list[nn.Parameter]:
        """Parameters trained by L_action (Eq. 9) at ``model_lr``: ASDM RSSM, bridge (or own
        encoder), decoder, context encoder, reward head."""
        mods = [self.rssm, self.context_encoder, self.decoder, self.reward, self.bridge,
                self.encoder]
        return [p for m in mods if m is not None for p in m.parameters()]

    def _make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """One Adam per part: "asdm" (model_lr); "dae" and "dynamics" for the stack.

        The stack learns slowly (dae_lr, dynamics_lr; Eq. 7, 8) where its weights are
        pre-trained; at model_lr where they start random (no-pre; no-dyn's dynamics) or, as
        in APV / IPV, where L_action trains the pre-trained encoder and RSSM."""
        cfg, v = self.config, self.variant

        def make(params, lr: float) -> torch.optim.Optimizer:
            return adam(params, lr, cfg.adam_eps, cfg.performance.fused_adam)

        opts = {"asdm": make(self.asdm_parameters(), cfg.model_lr)}
        if self.pretrained is not None:
            if v.uses_dae:
                opts["dae"] = make(self.pretrained.mae.parameters(),
                                   cfg.model_lr if v.random_init else cfg.dae_lr)
            fast = v.random_init or v.reinit_dynamics or v.decoder == "pretrained"
            owned = {id(p) for p in self.asdm_parameters()}
            stack = [p for p in self.pretrained.dynamics.parameters() if id(p) not in owned]
            opts["dynamics"] = make(stack, cfg.model_lr if fast else cfg.dynamics_lr)
        return opts

    def stack_frozen(self) -> bool:
        """Whether this update leaves the pre-trained encoder and RSSM as they are (APV / IPV
        on Meta-World during the warm-up updates)."""
        return (self.variant.freeze_stack_in_warmup and self.config.benchmark == "metaworld"
                and self.updates < self.config.warmup_updates)

    # --------------------------------------------------------------------------- the stack
    @property
    def context(self) -> int:
        """Steps before each training sequence that a^agg of its first steps reads
        (agents/model/aggregation.py): ``agg_window - 1`` with a DAE, else 0."""
        return self.config.agg_window - 1 if self.variant.uses_dae else 0

    def aggregate(self, batch: dict[str, Tensor], context: int = 0) -> Tensor | None:
        """a^agg [B, T, d] from the pre-trained DAE (None for variants without it).

        ``batch`` holds ``context`` steps before the T steps whose a^agg is returned; each step
        reads its episode's block (agents/model/aggregation.py). Without ``episode_step`` in the
        batch its first row counts as an episode start."""
        if self.pretrained is None or not self.variant.uses_dae:
            return None
        is_first = batch["is_first"]
        step = batch.get("episode_step")
        if step is None:
            step = steps_since_first(is_first)
        positions, segments = episode_blocks(step, is_first, self.config.agg_window)
        start = 0
        if context:  # drop the context rows that no block of the T steps reaches
            start = context - int(positions[:, context].max())
        clip = {k: batch[k][:, start:] for k in ATOMIC_KEYS}
        a_agg = self.pretrained.mae.aggregate(clip, positions[:, start:], segments[:, start:])
        return a_agg[:, context - start:]

    def mae_loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """L_MAE^ft (Eq. 7) on the training sequences, cut into pre-training-like clips: on
        ``mae_fraction`` of them (a random subset, at least one) when that is below 1."""
        rows = sample_rows(batch["is_first"].shape[0], self.config.mae_fraction, self.generator,
                           self.device)
        if rows is not None:
            batch = {k: v[rows] for k, v in batch.items()}
        is_first = batch["is_first"]
        step = batch.get("episode_step")
        if step is None:
            step = steps_since_first(is_first)
        positions, segments = sequence_blocks(step, is_first, self.config.agg_window)
        return self.pretrained.mae.loss(batch, self.generator, positions, segments)

    def embed(self, pixels: Tensor, z_feat: Tensor | None, image_embed: Tensor | None = None
              ) -> Tensor:
        """The ASDM's observation input: Adapter(z_t) [+ image embedding], or the own encoder's
        embedding (``scratch``). ``image_embed`` is the pre-trained encoder's output for
        ``pixels`` when the caller has it (computed here otherwise). Gradients reach ``z_feat``
        and ``image_embed`` as the caller leaves them (``z_grad``, see :meth:`train_step`)."""
        if self.pretrained is None:
            return self.encoder(pixels)
        x = self.bridge(z_feat)
        if self.config.use_image_embed:
            if image_embed is None:
                image_embed = self.pretrained.dynamics.encoder(pixels)
            x = torch.cat([x, image_embed.to(x.dtype)], -1)
        return x

    def to_torch(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """A replay batch or a step's observations (numpy) as tensors on the model's device.

        Here the mask becomes bool (the replay samples it so already; the environments emit
        0/1 floats): what the DAE reads."""
        out = {}
        for key, value in batch.items():
            t = torch.as_tensor(value)
            if key == "atomic_mask" and t.dtype != torch.bool:
                t = t > 0.5
            out[key] = t.to(self.device, non_blocking=True)
        return out

    def losses(self, batch: dict[str, Any], context: int = 0
               ) -> tuple[dict[str, Tensor], dict[str, float], RSSMState]:
        """The world-model losses of one replay batch [B, context + T, ...], not yet summed.

        Returns ({"mae": L_MAE^ft (Eq. 7), "dyn": L_dyn^ft (Eq. 8), "action": L_action (Eq. 9)}
        -- the terms the variant has --, metrics, ASDM posterior [B, T]). The first ``context``
        steps only feed a^agg of the T steps (the replay's ``context``); every loss is over the
        T steps. With ``z_grad="stack"`` L_action's gradient also flows into z_t (and the image
        embedding), i.e. into the pre-trained latent dynamics model, its encoder and, through
        a^agg, the DAE; with ``"detached"`` the pre-trained stack moves by Eq. 7 and 8 only."""
        full = self.to_torch(batch)
        batch = {k: v[:, context:] for k, v in full.items()} if context else full
        cfg = self.config
        pixels, is_first = batch["pixels"], batch["is_first"]
        metrics: dict[str, float] = {}
        losses: dict[str, Tensor] = {}
        b, t = pixels.shape[:2]
        decode = sample_frames(b, t, cfg.decode_fraction, self.generator, self.device)
        speed = cfg.performance
        with autocast(self.device, cpu=speed.cpu_bf16_world_model, enabled=speed.amp):
            z_feat = image_embed = None
            if self.pretrained is not None:
                if self.variant.uses_dae:
                    losses["mae"], m = self.mae_loss(batch)  # Eq. 7
                    metrics.update({f"dae/{k}": v for k, v in m.items()})
                    metrics["dae/loss_mae_ft"] = float(losses["mae"].detach())
                a_agg = self.aggregate(full, context)
                dynamics = self.pretrained.dynamics
                image_embed = dynamics.encoder(pixels)
                if self.variant.dyn_loss:
                    losses["dyn"], m, z_post = dynamics.loss(
                        pixels, a_agg, is_first, embed=image_embed, decode=decode)  # Eq. 8
                    metrics.update({f"dyn/{k}": v for k, v in m.items()})
                    metrics["dyn/loss_dyn_ft"] = float(losses["dyn"].detach())
                else:  # APV / IPV: the action-free model's own loss has weight 0
                    z_post, _ = dynamics.observe(pixels, a_agg, is_first, embed=image_embed)
                z_feat = self.pretrained.dynamics.rssm.feature(z_post)
                if self.z_grad == "detached":
                    z_feat, image_embed = z_feat.detach(), image_embed.detach()
            losses["action"], m, post = self.action_loss(batch, z_feat, image_embed,
                                                         decode)  # Eq. 9
            metrics.update(m)
        return losses, metrics, post

    def train_step(self, batch: dict[str, Any], context: int = 0
                   ) -> tuple[dict[str, float], RSSMState]:
        """One update of Eq. 7, 8 and 9 (:meth:`losses`): one backward pass of their sum, then
        each part's optimizer steps at its own rate.

        Returns the metrics and the ASDM posterior (detached, [B, T]): the start states of
        imagination."""
        losses, metrics, post = self.losses(batch, context)
        total = sum(losses.values())
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        frozen = self.stack_frozen()
        for name, opt in self.optimizers.items():
            params = [p for g in opt.param_groups for p in g["params"]]
            norm = torch.nn.utils.clip_grad_norm_(params, self.config.grad_clip)
            metrics[f"grad_norm/{name}"] = float(norm)
            if not (frozen and name == "dynamics"):
                opt.step()
        self.updates += 1
        metrics["wm/loss_total"] = float(total.detach())
        return metrics, post.detach()

    def action_loss(self, batch: dict[str, Tensor], z_feat: Tensor | None,
                    image_embed: Tensor | None = None, decode: Tensor | None = None
                    ) -> tuple[Tensor, dict[str, float], RSSMState]:
        """L_action of Eq. 9: -ln p(o|s,c) - beta_r ln p(r|s) + beta_s KL[q(s|.) || p(s|.)].

        ``decode`` [B, k]: the time steps whose image term is computed (all when None)."""
        cfg = self.config
        pixels, action, is_first = batch["pixels"], batch["action"], batch["is_first"]
        post, prior = self.rssm.observe(self.embed(pixels, z_feat, image_embed), action,
                                        is_first)
        feat = self.rssm.feature(post)
        b, t = pixels.shape[:2]
        feat_img, target_img = feat, pixels
        if decode is not None:
            feat_img, target_img = select_frames(feat, decode), select_frames(pixels, decode)
        if self.context_encoder is None:  # APV: the pre-trained plain decoder
            recon = self.decoder(feat_img)
        else:  # the context c: one random frame of each sequence
            pick = torch.randint(0, t, (b,), device=pixels.device)
            context = self.context_encoder(pixels[torch.arange(b, device=pixels.device), pick])
            recon = self.decoder(feat_img, context)
        loss_image = image_nll(recon, target_img)
        target = batch["reward"].float()
        metrics: dict[str, float] = {}
        if self.intrinsic is not None and z_feat is not None:
            with no_autocast(self.device):  # the kNN queue is float32
                bonus = self.intrinsic(z_feat.detach().float()).to(target.device)
            target = target + cfg.intrinsic_weight * bonus
            metrics["wm/intrinsic_bonus"] = float(bonus.mean())
        reward_pred = self.reward(feat).squeeze(-1).float()
        loss_reward = (0.5 * (reward_pred - target) ** 2).mean()  # unit-variance Gaussian
        loss_kl, kl = self.rssm.kl_loss(post, prior)  # balance and free nats of config.rssm
        # every term is a per-step mean over [B, T] (Eq. 9's sum over t divided by T)
        loss = loss_image + cfg.beta_r * loss_reward + cfg.beta_s * loss_kl
        metrics.update({"wm/loss_image": float(loss_image.detach()),
                        "wm/loss_reward": float(loss_reward.detach()),
                        "wm/kl": float(kl.detach()), "wm/loss_action": float(loss.detach())})
        return loss, metrics, post

    # ---------------------------------------------------------------------- collection filter
    def initial_filter(self, num_envs: int) -> FilterState:
        """The filter state before the first observation of ``num_envs`` environments."""
        z = None
        if self.pretrained is not None:
            z = self.pretrained.dynamics.rssm.initial(num_envs)
        windows = None
        if self.variant.uses_dae:
            windows = BlockWindows(num_envs, self.config.agg_window)
        return FilterState(z=z, s=self.rssm.initial(num_envs), windows=windows)

    def online_aggregate(self, windows: BlockWindows, obs: dict[str, Tensor], is_first: Tensor
                         ) -> Tensor:
        """a^agg [N, d] of the newest step of N envs on the acting side: each env's tokens join
        its block window (agents/model/aggregation.py) and the DAE reads the window."""
        rows = []
        for i in range(obs["atomic_mask"].shape[0]):
            clip = windows.push(i, {k: obs[k][i] for k in ATOMIC_KEYS}, bool(is_first[i]))
            rows.append(self.pretrained.mae.aggregate(clip)[:, -1])
        return torch.cat(rows, 0)

    @torch.no_grad()
    def filter_step(self, state: FilterState, obs: dict[str, Any], prev_action: Tensor,
                    is_first: Tensor) -> FilterState:
        """z_t ~ q(z_t | z_{t-1}, a^agg_{t-1}, o_t), s_t ~ q(s_t | s_{t-1}, a_{t-1}, z_t)
        (Algorithm 2 line 7) for a batch of environments: ``obs`` values [N, ...]."""
        obs = self.to_torch(obs)
        pixels = obs["pixels"]
        is_first = is_first.to(self.device).bool()
        z_feat = None
        z = state.z
        if self.pretrained is not None:
            a_agg = None
            if state.windows is not None:
                a_agg = self.online_aggregate(state.windows, obs, is_first)
            embed = self.pretrained.dynamics.encoder(pixels)
            z, _ = self.pretrained.dynamics.rssm.obs_step(z, a_agg, embed, is_first)
            z_feat = self.pretrained.dynamics.rssm.feature(z)
        s, _ = self.rssm.obs_step(state.s, prev_action.to(self.device).float(),
                                  self.embed(pixels, z_feat), is_first)
        return FilterState(z=z, s=s, windows=state.windows)

    def state_dict_all(self) -> dict[str, Any]:
        """Weights, optimizer states, the intrinsic bonus and the masking generator."""
        return {
            "model": self.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "intrinsic": None if self.intrinsic is None else self.intrinsic.state_dict(),
            "generator": self.generator.get_state(),
            "updates": self.updates,
        }

    def load_state_dict_all(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict_all`."""
        self.load_state_dict(state["model"])
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        if self.intrinsic is not None and state.get("intrinsic") is not None:
            self.intrinsic.load_state_dict(state["intrinsic"])
        self.generator.set_state(state["generator"].cpu())  # a CPU ByteTensor on every device
        self.updates = int(state.get("updates", 0))
