"""What PreferenceFlow needs from a frozen flow-matching policy: the `FlowBackbone` protocol.

The scorer, the losses and the sampler only need four things from the base: encode an observation once
(conditioning tokens + mask, plus whatever the sampler reuses), the velocity at (x_t, t), the time convention, and
which action dims are real. Each supported LeRobot policy gets an adapter that provides them by calling the
policy's own code (`pi05.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, get_args

import torch
from torch import Tensor

# Which frozen tokens the scorer reads: the base's prefix input embeddings, or its prefix hidden states.
FeatureSource = Literal["prefix_embeddings", "prefix_hidden_states"]
FEATURE_SOURCES: tuple[str, ...] = get_args(FeatureSource)
# x_t = t·noise + (1 − t)·action, sampled from t = 1 to t = 0 with dt = −1/T (pi0, pi05, SmolVLA: LeRobot's
# `policies/common/flow_matching.py`).
NOISE_AT_1 = "noise_at_1"


@dataclass
class EncodedObservation:
    """One prefix pass of the frozen base, reused by every flow step of one chunk.

    Attributes:
        tokens: (B, P, D) float32 conditioning tokens Z_s read by the scorer.
        mask: (B, P) bool, True for valid tokens (m_s).
        sampler_state: whatever the base's velocity needs again (pi05: prefix pad mask + KV cache).
    """

    tokens: Tensor
    mask: Tensor
    sampler_state: Any

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]


class FlowBackbone(Protocol):
    """What PreferenceFlow needs from a frozen flow-matching policy."""

    time_convention: str  # NOISE_AT_1 for every backbone so far
    chunk_size: int  # H, steps per sampled chunk
    padded_action_dim: int  # width of x_t and v (pi05: max_action_dim = 32)
    action_dim: int  # real action dims; the rest is padding and never guided
    conditioning_dim: int  # D of the conditioning tokens
    num_inference_steps: int

    def encode(self, batch: dict[str, Tensor]) -> EncodedObservation:
        """One prefix pass over a preprocessed batch: the scorer's tokens and the sampler's reusable state."""

    def velocity(self, encoded: EncodedObservation, x_t: Tensor, t: Tensor) -> Tensor:
        """v(x_t, t), (B, H, padded_action_dim), from the frozen base; t is (B,) in the backbone's convention."""

    def sample_noise(self, batch_size: int, device: torch.device) -> Tensor:
        """The base's own initial noise, (B, H, padded_action_dim)."""

    def repeat(self, encoded: EncodedObservation, n: int) -> EncodedObservation:
        """Each observation repeated n times (row i → rows i·n … i·n+n−1) without a second prefix pass."""

    @property
    def device(self) -> torch.device: ...
