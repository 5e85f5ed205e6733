"""What every policy adapter shares: the checks of its inputs, copying and repeating what it keeps between flow
steps (KV caches, masks, states), noise, device."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from .protocol import FEATURE_SOURCES, NOISE_AT_1, EncodedObservation, FeatureSource


def copy_cache(cache):
    """A new `DynamicCache` holding copies of `cache`'s tensors: whatever a forward pass appends to or crops
    from the copy (SmolVLA crops in place after each step) never reaches the original."""
    from transformers.cache_utils import DynamicCache

    return DynamicCache(tuple(cache))


def repeat_rows(value: Any, n: int) -> Any:
    """Each row repeated n times (row i → rows i·n … i·n+n−1), for tensors, KV caches and tuples of them."""
    from transformers.cache_utils import DynamicCache

    if isinstance(value, Tensor):
        return value.repeat_interleave(n, 0)
    if isinstance(value, DynamicCache):
        return DynamicCache(tuple((k.repeat_interleave(n, 0), v.repeat_interleave(n, 0), sw) for k, v, sw in value))
    if isinstance(value, tuple):
        return tuple(repeat_rows(item, n) for item in value)
    raise TypeError(f"repeat_rows: cannot repeat a {type(value).__name__}.")


class PolicyBackbone:
    """Base of the adapters: holds the LeRobot policy (`policy_class`) and its model; subclasses set the sizes
    and implement `encode` and `velocity` by calling the policy's own code."""

    time_convention = NOISE_AT_1
    policy_class: type = object

    def __init__(self, policy, feature_source: FeatureSource = "prefix_hidden_states"):
        if not isinstance(policy, self.policy_class):
            raise TypeError(f"{type(self).__name__} needs a {self.policy_class.__name__}, got "
                            f"{type(policy).__name__}.")
        if feature_source not in FEATURE_SOURCES:
            raise ValueError(f"feature_source must be one of {FEATURE_SOURCES}, got {feature_source!r}.")
        self.policy = policy
        self.model = policy.model
        self.feature_source = feature_source
        cfg = policy.config
        self.chunk_size = cfg.chunk_size
        self.padded_action_dim = cfg.max_action_dim
        self.action_dim = cfg.output_features["action"].shape[0]
        self.prefix_encodes = 0  # counted so tests and benchmarks can check "once per chunk"

    def select_features(self, embeddings: Tensor, hidden: Tensor, pad_masks: Tensor) -> tuple[Tensor, Tensor]:
        """(tokens, mask) of `feature_source` from the prefix pass's input embeddings and last hidden states."""
        if self.feature_source == "prefix_hidden_states":
            return hidden, pad_masks
        if self.feature_source == "prefix_embeddings":
            return embeddings, pad_masks
        return torch.cat([embeddings, hidden], dim=1), torch.cat([pad_masks, pad_masks], dim=1)

    def sample_noise(self, batch_size: int, device: torch.device) -> Tensor:
        return self.model.sample_noise((batch_size, self.chunk_size, self.padded_action_dim), device)

    def repeat(self, encoded: EncodedObservation, n: int) -> EncodedObservation:
        """Each observation repeated n times (row i → rows i·n … i·n+n−1), without a second prefix pass."""
        return replace(encoded, tokens=repeat_rows(encoded.tokens, n), mask=repeat_rows(encoded.mask, n),
                       sampler_state=repeat_rows(encoded.sampler_state, n))

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device
