"""What PreferenceFlow needs from a frozen flow-matching policy: the `FlowBackbone` protocol.

The scorer, the losses and the sampler only need four things from the base: encode an observation once
(conditioning tokens + mask, plus whatever the sampler reuses), the velocity at (x_t, t), the time convention, and
which action dims are real. Each supported LeRobot policy gets an adapter that provides them by calling the
policy's own code (`pi05.py`, `pi0.py`, `smolvla.py`; chosen by `registry.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, get_args

import torch
from torch import Tensor

# Which frozen tokens the scorer reads: the base's prefix input embeddings, or its prefix hidden states.
# What the scorer reads of the base's prefix: its input embeddings (images and prompt as the VLM receives them),
# the last layer's hidden states, or both as one sequence (each token twice, embedding then hidden state).
FeatureSource = Literal["prefix_embeddings", "prefix_hidden_states", "prefix_both"]
FEATURE_SOURCES: tuple[str, ...] = get_args(FeatureSource)
# Time conventions. Everything downstream (guidance, reranking, RTC, the inverter) runs in LeRobot's
# `euler_integrate` time: x_t = t·noise + (1 − t)·action, sampled from t = 1 to t = 0 with dt = −1/T,
# v ≈ noise − action, so â0 = x_t − t·v (pi0, pi05, SmolVLA: LeRobot's `policies/common/flow_matching.py`).
NOISE_AT_1 = "noise_at_1"
# x_t = (1 − t)·noise + t·action, sampled from t = 0 to t = 1, v ≈ action − noise (GR00T's): adapted once, in
# `registry.make_backbone`, by `as_noise_at_1` (time-reversed: t' = 1 − t, v' = −v).
NOISE_AT_0 = "noise_at_0"
TIME_CONVENTIONS = (NOISE_AT_1, NOISE_AT_0)


@dataclass
class EncodedObservation:
    """One prefix pass of the frozen base, reused by every flow step of one chunk.

    Attributes:
        tokens: (B, P, D) float32 conditioning tokens Z_s read by the scorer.
        mask: (B, P) bool, True for valid tokens (m_s).
        sampler_state: whatever the base's velocity needs again (pi05, SmolVLA: prefix pad mask + KV cache;
            pi0: also the state).
    """

    tokens: Tensor
    mask: Tensor
    sampler_state: Any

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]


class FlowBackbone(Protocol):
    """What PreferenceFlow needs from a frozen flow-matching policy."""

    time_convention: str  # one of TIME_CONVENTIONS (every adapter so far: NOISE_AT_1); see `as_noise_at_1`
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


def check_time_convention(convention: str) -> str:
    if convention not in TIME_CONVENTIONS:
        raise ValueError(f"Unknown flow time convention {convention!r}; a backbone declares one of "
                         f"{', '.join(TIME_CONVENTIONS)} (see backbones/protocol.py).")
    return convention


def clean_estimate(x_t: Tensor, t: Tensor, v: Tensor) -> Tensor:
    """â0 = x_t − t·v, the one-Euler-step estimate of the clean chunk in NOISE_AT_1 time; t is (B,)."""
    return x_t - t[:, None, None] * v


class TimeReversed:
    """A NOISE_AT_0 backbone seen in NOISE_AT_1 time (t' = 1 − t, v' = −v), which LeRobot's `euler_integrate`
    (t from 1 to 0, also RTC's loop) integrates: x + dt'·v' = x + (1/T)·v, the backbone's own Euler step."""

    time_convention = NOISE_AT_1

    def __init__(self, backbone: FlowBackbone):
        self.inner = backbone

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def velocity(self, encoded: EncodedObservation, x_t: Tensor, t: Tensor) -> Tensor:
        return -self.inner.velocity(encoded, x_t, 1 - t)

    def repeat(self, encoded: EncodedObservation, n: int) -> EncodedObservation:
        return self.inner.repeat(encoded, n)


def as_noise_at_1(backbone: FlowBackbone) -> FlowBackbone:
    """The backbone in the time convention of LeRobot's `euler_integrate`, which every sampler here uses
    (`registry.make_backbone` applies it; a hand-built backbone in another time needs it too)."""
    if check_time_convention(backbone.time_convention) == NOISE_AT_1:
        return backbone
    return TimeReversed(backbone)
