"""The Adapter between the pre-trained latent dynamics model and the ASDM (Section 11.2).

The ASDM's observation input is the pre-trained posterior feature z_t = [h_t, z^stoch_t]
(deterministic GRU state and S one-hot groups of C classes), mapped by the Adapter. The paper
shows that a plain MLP projection is not enough; our Adapter is a *gated residual adapter with
FiLM-conditioned attention over the stochastic groups*:

1. a linear base path ``W z`` (what a projection would give);
2. a structured path: each of the S stochastic groups becomes a token (one-hot group -> shared
   linear embedding + a learned group-position embedding); the tokens are modulated by FiLM from
   the deterministic state (``gamma, beta = f(LN(h))``), mixed by one multi-head self-attention
   layer and a token MLP (pre-LN, residual), then flattened and projected;
3. a gate ``sigmoid(g(LN(z)))`` per output unit, initialised almost closed (bias -2), that scales
   the structured path before it is added to the base path; then LayerNorm + ELU.

So the Adapter starts close to a linear projection and can learn interactions between latent
groups and the deterministic state that a per-unit MLP has to discover unstructured.
:class:`MLPProjection` is the "MLP Projection" ablation.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


class Adapter(nn.Module):
    """Gated residual adapter over the pre-trained posterior feature (deter + stoch groups).

    Args:
        deter: width of the deterministic part h_t.
        stoch: S, number of categorical groups.
        classes: C, classes per group (the stochastic part is S * C wide).
        out_dim: width of the output (the ASDM's observation input).
        group_dim: token width of one stochastic group.
        heads: attention heads over the S group tokens.
    """

    def __init__(
        self, deter: int, stoch: int, classes: int, out_dim: int, group_dim: int = 64,
        heads: int = 4,
    ) -> None:
        super().__init__()
        if group_dim % heads:
            raise ValueError(f"group_dim ({group_dim}) must be divisible by heads ({heads})")
        self.deter, self.stoch, self.classes = deter, stoch, classes
        self.in_dim = deter + stoch * classes
        self.out_dim = out_dim
        self.base = nn.Linear(self.in_dim, out_dim)
        self.group_embed = nn.Linear(classes, group_dim)
        self.group_pos = nn.Parameter(torch.randn(stoch, group_dim) * 0.02)
        self.film = nn.Sequential(nn.LayerNorm(deter), nn.Linear(deter, 2 * group_dim))
        nn.init.zeros_(self.film[1].weight)
        nn.init.zeros_(self.film[1].bias)
        self.attn_norm = nn.LayerNorm(group_dim)
        self.attn = nn.MultiheadAttention(group_dim, heads, batch_first=True)
        self.mlp_norm = nn.LayerNorm(group_dim)
        self.mlp = nn.Sequential(
            nn.Linear(group_dim, 2 * group_dim), nn.ELU(), nn.Linear(2 * group_dim, group_dim)
        )
        self.structured = nn.Linear(stoch * group_dim + deter, out_dim)
        self.gate = nn.Sequential(nn.LayerNorm(self.in_dim), nn.Linear(self.in_dim, out_dim))
        nn.init.constant_(self.gate[1].bias, -2.0)
        self.out_norm = nn.LayerNorm(out_dim)

    def forward(self, feat: Tensor) -> Tensor:
        """``feat`` [..., deter + stoch*classes] -> [..., out_dim]."""
        if feat.shape[-1] != self.in_dim:
            raise ValueError(f"Adapter expects [..., {self.in_dim}], got {tuple(feat.shape)}")
        lead = feat.shape[:-1]
        x = feat.reshape(-1, self.in_dim)
        h, z = x[:, : self.deter], x[:, self.deter :]
        tokens = self.group_embed(z.reshape(-1, self.stoch, self.classes)) + self.group_pos
        gamma, beta = self.film(h).unsqueeze(1).chunk(2, dim=-1)
        tokens = tokens * (1.0 + gamma) + beta  # FiLM from the deterministic state
        q = self.attn_norm(tokens)
        tokens = tokens + self.attn(q, q, q, need_weights=False)[0]
        tokens = tokens + self.mlp(self.mlp_norm(tokens))
        structured = self.structured(torch.cat([tokens.flatten(1), h], dim=-1))
        out = self.base(x) + torch.sigmoid(self.gate(x)) * structured
        return F.elu(self.out_norm(out)).reshape(*lead, self.out_dim)


class MLPProjection(nn.Module):
    """The "MLP Projection" ablation (Section 11.2): Linear -> LayerNorm -> ELU -> Linear, then
    the same output LayerNorm + ELU as the Adapter, so the two differ only in what lies before
    their output normalisation."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = hidden or out_dim
        self.in_dim, self.out_dim = in_dim, out_dim
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ELU(), nn.Linear(hidden, out_dim)
        )
        self.out_norm = nn.LayerNorm(out_dim)

    def forward(self, feat: Tensor) -> Tensor:
        """``feat`` [..., in_dim] -> [..., out_dim]."""
        if feat.shape[-1] != self.in_dim:
            raise ValueError(f"MLPProjection expects [..., {self.in_dim}], got {tuple(feat.shape)}")
        return F.elu(self.out_norm(self.net(feat)))
