"""`FlowBackbone` over LeRobot's `PI0Policy`: pi05's prefix (`embed_prefix`, prefix forward with KV cache), but
pi0 feeds the state to the action expert (`denoise_step(state, …)` → `embed_suffix(state, x_t, t)`), not to the
prefix. The scorer must see the state too, so `encode` appends one *state token* to the conditioning: the padded,
normalised state in its first `max_state_dim` channels, zeros elsewhere (the scorer's LayerNorm + projection
learn to read it; nothing of the frozen base changes)."""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot.policies.pi0.modeling_pi0 import PI0Policy

from .pi05 import PI05Backbone
from .protocol import EncodedObservation


class PI0Backbone(PI05Backbone):
    """`FlowBackbone` over a LeRobot `PI0Policy` (pi0 or pi0_small)."""

    policy_class = PI0Policy

    def __init__(self, policy, feature_source="prefix_hidden_states"):
        super().__init__(policy, feature_source)
        if self.policy.config.max_state_dim > self.conditioning_dim:
            raise ValueError(f"pi0: the state token needs max_state_dim ({self.policy.config.max_state_dim}) ≤ the "
                             f"prefix width ({self.conditioning_dim}).")

    def state_token(self, state: Tensor) -> Tensor:
        """(B, max_state_dim) → (B, 1, D): the state written into the first channels of one extra token."""
        token = state.new_zeros(state.shape[0], 1, self.conditioning_dim, dtype=torch.float32)
        token[:, 0, : state.shape[1]] = state.to(torch.float32)
        return token

    def encode(self, batch: dict[str, Tensor]) -> EncodedObservation:
        """pi0's prefix pass plus the state token; the sampler keeps the state for `denoise_step`."""
        embs, hidden, pad_masks, past_key_values = self._prefix_pass(batch)
        tokens, mask = self.select_features(embs, hidden, pad_masks)
        state = self.policy.prepare_state(batch)
        tokens = torch.cat([tokens.to(torch.float32), self.state_token(state)], dim=1)
        mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)
        return EncodedObservation(tokens=tokens, mask=mask, sampler_state=(pad_masks, past_key_values, state))

    def velocity(self, encoded: EncodedObservation, x_t: Tensor, t: Tensor) -> Tensor:
        """v(x_t, t) from pi0's `denoise_step` (which clones the KV cache itself)."""
        prefix_pad_masks, past_key_values, state = encoded.sampler_state
        return self.model.denoise_step(state=state, prefix_pad_masks=prefix_pad_masks,
                                       past_key_values=past_key_values, x_t=x_t, timestep=t)
