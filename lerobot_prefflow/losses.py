"""PreferenceFlow's training objective (paper Eqs. "bt-probability" to "total-pref-loss"), as pure functions.

All inputs are in the base policy's normalised action coordinates. Each function returns a scalar tensor.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def bradley_terry_loss(preferred_scores: Tensor, rejected_scores: Tensor, temperature: float = 1.0) -> Tensor:
    """−log σ((F(s, a⁺) − F(s, a⁻)) / τ), averaged. log 2 at equal scores; invariant to a common shift."""
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}.")
    return -F.logsigmoid((preferred_scores - rejected_scores) / temperature).mean()


def gradient_norm(grads: Tensor) -> Tensor:
    """‖∇_a F‖₂ per sample over the whole (K, A) chunk, shape (B,)."""
    return grads.flatten(1).norm(dim=1)


def gradient_cap_loss(preferred_grads: Tensor, rejected_grads: Tensor, max_norm: float) -> Tensor:
    """E[(ℓ(a⁺) + ℓ(a⁻)) / 2] with ℓ(a) = max(0, ‖∇_a F‖ − g_max)²: zero while gradients stay below g_max."""
    def penalty(grads: Tensor) -> Tensor:
        return F.relu(gradient_norm(grads) - max_norm).square()

    return ((penalty(preferred_grads) + penalty(rejected_grads)) / 2).mean()


def zero_gradient_loss(anchor_grads: Tensor) -> Tensor:
    """E[‖∇_a F(s, a_E + ε)‖²] on noisy expert-demo actions: no guidance where the expert's routine lies."""
    return anchor_grads.flatten(1).square().sum(dim=1).mean()


def total_preference_loss(
    preference: Tensor, cap: Tensor, zero: Tensor, lambda_cap: float, lambda_zero: float
) -> Tensor:
    """L_pref + λ_cap·L_cap + λ_zero·L_zero."""
    return preference + lambda_cap * cap + lambda_zero * zero


def pair_accuracy(preferred_scores: Tensor, rejected_scores: Tensor) -> Tensor:
    """Fraction of pairs ranked the right way (ties count as wrong)."""
    return (preferred_scores > rejected_scores).float().mean()


def noisy_anchor_actions(actions: Tensor, sigma: float, generator: torch.Generator | None = None) -> Tensor:
    """a_E + ε, ε ~ N(0, σ_a² I)."""
    noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
    return actions + sigma * noise


def other_episode_partner(episodes: Tensor) -> tuple[Tensor, Tensor]:
    """For each row, the index of the nearest following row (cyclically) from another episode, and whether one
    exists: the partner whose human chunk serves as the cross-state negative."""
    n = episodes.shape[0]
    partner = torch.arange(n, device=episodes.device)
    found = torch.zeros(n, dtype=torch.bool, device=episodes.device)
    for shift in range(1, n):
        candidate = (torch.arange(n, device=episodes.device) + shift) % n
        take = ~found & (episodes[candidate] != episodes)
        partner = torch.where(take, candidate, partner)
        found |= take
        if bool(found.all()):
            break
    return partner, found


def cross_state_loss(own_scores: Tensor, other_scores: Tensor, temperature: float = 1.0) -> Tensor:
    """Bradley–Terry of a state's own human chunk over another state's human chunk, both scored at that state."""
    return bradley_terry_loss(own_scores, other_scores, temperature)
