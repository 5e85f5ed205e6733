"""The preference scorer F(s, a[0:K]) of PreferenceFlow (paper, Eq. "preference-model").

    c_j = CrossAttn(q_j(a_j), Z_s, m_s)      each action step queries the frozen conditioning tokens on its own
    f_j = h(c_j, j)                           a score head per step, fed only by the cross-attention output
    F   = mean_j f_j

There is deliberately no residual from the action token to the head and, by default, no attention between action
steps: F depends on a_j only through where step j looks in the state, so each step gets its own gradient and the
score cannot lean on global action style. `temporal_self_attention=True` adds self-attention among the steps
before the heads (the paper's architecture ablation).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class MultiHeadAttention(nn.Module):
    """Plain multi-head attention.

    Written out (not `nn.MultiheadAttention`) because the gradient-cap and zero-gradient losses differentiate
    ∇_a F again w.r.t. the scorer, and PyTorch's fused CPU attention kernels have no double backward.
    """

    def __init__(self, width: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)
        self.dropout = nn.Dropout(dropout)

    def keys_values(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Per-head keys and values of the context, each (B, h, P, w/h)."""
        b, p, w = context.shape
        k, v = self.kv(context).view(b, p, 2, self.num_heads, w // self.num_heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, queries: Tensor, context: Tensor, context_pad: Tensor | None = None,
                keys_values: tuple[Tensor, Tensor] | None = None) -> Tensor:
        b, n, w = queries.shape
        h = self.num_heads
        q = self.q(queries).view(b, n, h, w // h).transpose(1, 2)  # (B, h, N, w/h)
        k, v = keys_values if keys_values is not None else self.keys_values(context)  # (B, h, P, w/h)
        logits = q @ k.transpose(-1, -2) * (w // h) ** -0.5  # (B, h, N, P)
        if context_pad is not None:
            logits = logits.masked_fill(context_pad[:, None, None, :], float("-inf"))
        weights = self.dropout(logits.softmax(dim=-1))
        return self.out((weights @ v).transpose(1, 2).reshape(b, n, w))


class CrossAttentionBlock(nn.Module):
    """Queries attend to the context; the output replaces the query (no query residual) and is refined by an MLP."""

    def __init__(self, width: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.query_norm = nn.LayerNorm(width)
        self.attn = MultiHeadAttention(width, num_heads, dropout)
        self.mlp_norm = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))

    def forward(self, queries: Tensor, context: Tensor, context_pad: Tensor,
                keys_values: tuple[Tensor, Tensor] | None = None) -> Tensor:
        attended = self.attn(self.query_norm(queries), context, context_pad, keys_values)
        return attended + self.mlp(self.mlp_norm(attended))


class TemporalSelfAttention(nn.Module):
    """Pre-norm self-attention among the K step representations (residual), for the architecture ablation."""

    def __init__(self, width: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.attn = MultiHeadAttention(width, num_heads, dropout)

    def forward(self, steps: Tensor) -> Tensor:
        normed = self.norm(steps)
        return steps + self.attn(normed, normed)


class PreferenceScorer(nn.Module):
    """F(s, a): per-step cross-attention scorer over frozen conditioning tokens.

    Args:
        conditioning_dim: D of the base's conditioning tokens Z_s.
        action_dim: real action dims A (padded dims are never scored).
        scored_steps: K, the scored prefix of the chunk.
        width, num_heads, num_layers: scorer size.
        temporal_self_attention: add self-attention among the K step representations (ablation).
    """

    def __init__(
        self,
        conditioning_dim: int,
        action_dim: int,
        scored_steps: int,
        width: int = 128,
        num_heads: int = 4,
        num_layers: int = 1,
        temporal_self_attention: bool = False,
        dropout: float = 0.0,
    ):
        super().__init__()
        if width % num_heads:
            raise ValueError(f"scorer width ({width}) must be divisible by scorer heads ({num_heads}).")
        self.scored_steps = scored_steps
        self.action_dim = action_dim
        self.context_proj = nn.Sequential(nn.LayerNorm(conditioning_dim), nn.Linear(conditioning_dim, width))
        self.action_proj = nn.Linear(action_dim, width)
        self.step_embedding = nn.Parameter(torch.randn(scored_steps, width) * 0.02)
        self.blocks = nn.ModuleList(CrossAttentionBlock(width, num_heads, dropout) for _ in range(num_layers))
        self.temporal = TemporalSelfAttention(width, num_heads, dropout) if temporal_self_attention else None
        self.head_norm = nn.LayerNorm(width)
        self.head_hidden = nn.Sequential(nn.Linear(width, width), nn.GELU())
        # h(c_j, j): one linear read-out per step.
        self.head_weight = nn.Parameter(torch.randn(scored_steps, width) * width**-0.5)
        self.head_bias = nn.Parameter(torch.zeros(scored_steps))

    def project_context(self, tokens: Tensor) -> Tensor:
        """(B, P, D) → (B, P, width). Depends only on the state: compute it once per chunk, not per flow step."""
        return self.context_proj(tokens)

    def precompute_keys_values(self, context: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Each block's attention keys/values: state-only, so guidance computes them once per chunk."""
        return [block.attn.keys_values(context) for block in self.blocks]

    def step_scores(self, context: Tensor, context_mask: Tensor, actions: Tensor,
                    keys_values: list[tuple[Tensor, Tensor]] | None = None) -> Tensor:
        """Per-step scores f_j, (B, K).

        Args:
            context: (B, P, width) from `project_context`.
            context_mask: (B, P) bool, True for valid tokens.
            actions: (B, K, A) normalised actions, the first K steps of the chunk, real dims only.
            keys_values: optional output of `precompute_keys_values(context)`.
        """
        if actions.shape[1:] != (self.scored_steps, self.action_dim):
            raise ValueError(
                f"scorer expects actions of shape (B, {self.scored_steps}, {self.action_dim}), "
                f"got {tuple(actions.shape)}."
            )
        h = self.action_proj(actions) + self.step_embedding
        pad = ~context_mask.bool()
        for i, block in enumerate(self.blocks):
            h = block(h, context, pad, None if keys_values is None else keys_values[i])
        if self.temporal is not None:
            h = self.temporal(h)
        h = self.head_hidden(self.head_norm(h))
        return (h * self.head_weight).sum(-1) + self.head_bias

    def forward(self, context: Tensor, context_mask: Tensor, actions: Tensor,
                keys_values: list[tuple[Tensor, Tensor]] | None = None) -> Tensor:
        """F(s, a) = mean_j f_j, shape (B,)."""
        return self.step_scores(context, context_mask, actions, keys_values).mean(-1)
