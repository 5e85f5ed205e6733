"""`FlowBackbone` over LeRobot's `SmolVLAPolicy` (smolvla, smolvla_small): its own `prepare_images`,
`prepare_state`, `embed_prefix` (state included), prefix forward and `denoise_step`, called as
`VLAFlowMatching.sample_actions` calls them.

SmolVLA's `denoise_step` appends the suffix K/V to the prefix cache and crops it back *in place*
(`past_key_values.crop(prefix_len)`). Guidance may call the velocity more than once per encoding (reranking,
gradients through the velocity, a failed step), and a crop on a cache that autograd or an exception left in
another state would corrupt every later step. So each velocity call runs on a copy of the cache
(`cache.copy_cache`, a few MB at SmolVLA's real size): the encoding stays exactly what the prefix pass produced.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from lerobot.policies.common.vla_utils import make_att_2d_masks
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from .cache import copy_cache, repeat_rows
from .protocol import FEATURE_SOURCES, NOISE_AT_1, EncodedObservation, FeatureSource


class SmolVLABackbone:
    """`FlowBackbone` over a LeRobot `SmolVLAPolicy`."""

    time_convention = NOISE_AT_1

    def __init__(self, policy: SmolVLAPolicy, feature_source: FeatureSource = "prefix_hidden_states"):
        if not isinstance(policy, SmolVLAPolicy):
            raise TypeError(f"SmolVLABackbone needs a SmolVLAPolicy, got {type(policy).__name__}.")
        if feature_source not in FEATURE_SOURCES:
            raise ValueError(f"feature_source must be one of {FEATURE_SOURCES}, got {feature_source!r}.")
        cfg = policy.config
        if not cfg.use_cache:
            raise ValueError("SmolVLABackbone needs the base's prefix KV cache (`use_cache=true`).")
        self.policy = policy
        self.model = policy.model
        self.feature_source = feature_source
        self.chunk_size = cfg.chunk_size
        self.padded_action_dim = cfg.max_action_dim
        self.action_dim = cfg.output_features["action"].shape[0]
        self.num_inference_steps = cfg.num_steps
        self.conditioning_dim = self.model.vlm_with_expert.config.text_config.hidden_size
        self.prefix_encodes = 0

    def encode(self, batch: dict[str, Tensor]) -> EncodedObservation:
        """SmolVLA's prefix pass (images, language, state), keeping the prefix tokens it discards."""
        self.prefix_encodes += 1
        images, img_masks = self.policy.prepare_images(batch)
        state = self.policy.prepare_state(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        embs, pad_masks, att_masks = self.model.embed_prefix(images, img_masks, tokens, masks, state=state)
        (hidden, _), past_key_values = self.model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad_masks, att_masks),
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        features = hidden if self.feature_source == "prefix_hidden_states" else embs
        return EncodedObservation(tokens=features.to(torch.float32), mask=pad_masks.bool(),
                                  sampler_state=(pad_masks, past_key_values))

    def velocity(self, encoded: EncodedObservation, x_t: Tensor, t: Tensor) -> Tensor:
        """v(x_t, t), (B, H, padded_action_dim), from SmolVLA's `denoise_step` on a copy of the prefix cache."""
        prefix_pad_masks, past_key_values = encoded.sampler_state
        return self.model.denoise_step(prefix_pad_masks=prefix_pad_masks, past_key_values=copy_cache(past_key_values),
                                       x_t=x_t, timestep=t)

    def sample_noise(self, batch_size: int, device: torch.device) -> Tensor:
        return self.model.sample_noise((batch_size, self.chunk_size, self.padded_action_dim), device)

    def repeat(self, encoded: EncodedObservation, n: int) -> EncodedObservation:
        return replace(encoded, tokens=repeat_rows(encoded.tokens, n), mask=repeat_rows(encoded.mask, n),
                       sampler_state=repeat_rows(encoded.sampler_state, n))

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device
