"""What guidance and the training losses need from a preference scorer: the `Scorer` protocol and ∇ₐF.

`scorer.py` holds the paper's scorer; anything with this interface can guide a backbone (the QGF baseline's critic
is the same network with another objective).
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor

KeysValues = list[tuple[Tensor, Tensor]]


class Scorer(Protocol):
    """F(s, a[0:K]) over a backbone's conditioning tokens, differentiable in the actions."""

    scored_steps: int  # K
    action_dim: int  # A, the real action dims

    def project_context(self, tokens: Tensor) -> Tensor:
        """(B, P, D) conditioning tokens → the scorer's context; state-only, so computed once per chunk."""

    def precompute_keys_values(self, context: Tensor) -> KeysValues | None:
        """State-only attention keys/values reused by every flow step of a chunk (None: nothing to reuse)."""

    def __call__(self, context: Tensor, context_mask: Tensor, actions: Tensor,
                 keys_values: KeysValues | None = None) -> Tensor:
        """F(s, a), shape (B,), for actions (B, K, A) in the base's normalised coordinates."""


def score_and_gradient(
    scorer: Scorer, context: Tensor, context_mask: Tensor, actions: Tensor, create_graph: bool,
    keys_values: KeysValues | None = None,
) -> tuple[Tensor, Tensor]:
    """F(s, a) and ∇_a F, the one gradient helper shared by the training penalties and by guidance.

    Because F is a per-sample function, ∇_a of sum_b F_b gives each sample's own gradient.

    Returns:
        scores (B,), grads (B, K, A). With `create_graph=True` the gradient is differentiable w.r.t. the scorer's
        parameters (for the gradient-cap and zero-gradient losses).
    """
    actions = actions if actions.requires_grad else actions.detach().requires_grad_(True)
    scores = scorer(context, context_mask, actions, keys_values=keys_values)
    (grads,) = torch.autograd.grad(scores.sum(), actions, create_graph=create_graph)
    return scores, grads
