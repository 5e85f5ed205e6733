"""`FlowBackbone` over LeRobot's `PI05Policy` (pi05, pi05_small): its own `embed_prefix`, prefix forward and
`denoise_step`, called as `PI05Pytorch.sample_actions` calls them; nothing of pi05 is re-implemented."""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from .cache import repeat_rows
from .protocol import FEATURE_SOURCES, NOISE_AT_1, EncodedObservation, FeatureSource


class PI05Backbone:
    """`FlowBackbone` over a LeRobot `PI05Policy` (pi05 or pi05_small)."""

    time_convention = NOISE_AT_1
    policy_class: type = PI05Policy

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
        self.num_inference_steps = cfg.num_inference_steps
        self.conditioning_dim = self.model.paligemma_with_expert.paligemma.config.text_config.hidden_size
        self.prefix_encodes = 0  # counted so tests and benchmarks can check "once per chunk"

    def _prefix_pass(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, object]:
        """The base's prefix embedding and prefix forward (as its `sample_actions`): tokens, pad mask, KV cache."""
        self.prefix_encodes += 1
        images, img_masks = self.policy._preprocess_images(batch)  # noqa: SLF001  (the policy's own preprocessing)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        embs, pad_masks, att_masks = self.model.embed_prefix(images, img_masks, tokens, masks)
        att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        position_ids = torch.cumsum(pad_masks, dim=1) - 1
        self.model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"  # noqa: SLF001
        (hidden, _), past_key_values = self.model.paligemma_with_expert.forward(
            attention_mask=att_4d,
            position_ids=position_ids,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        features = hidden if self.feature_source == "prefix_hidden_states" else embs
        return features.to(torch.float32), pad_masks, past_key_values

    def encode(self, batch: dict[str, Tensor]) -> EncodedObservation:
        """pi05's prefix pass (as in `PI05Pytorch.sample_actions`), keeping the tokens it discards."""
        tokens, pad_masks, past_key_values = self._prefix_pass(batch)
        return EncodedObservation(tokens=tokens, mask=pad_masks, sampler_state=(pad_masks, past_key_values))

    def velocity(self, encoded: EncodedObservation, x_t: Tensor, t: Tensor) -> Tensor:
        """v(x_t, t), shape (B, H, padded_action_dim), float32. pi05 clones the KV cache itself."""
        prefix_pad_masks, past_key_values = encoded.sampler_state
        return self.model.denoise_step(
            prefix_pad_masks=prefix_pad_masks, past_key_values=past_key_values, x_t=x_t, timestep=t
        )

    def sample_noise(self, batch_size: int, device: torch.device) -> Tensor:
        return self.model.sample_noise((batch_size, self.chunk_size, self.padded_action_dim), device)

    def repeat(self, encoded: EncodedObservation, n: int) -> EncodedObservation:
        """Each observation repeated n times (row i → rows i·n … i·n+n−1), without a second prefix pass."""
        return replace(encoded, tokens=repeat_rows(encoded.tokens, n), mask=repeat_rows(encoded.mask, n),
                       sampler_state=repeat_rows(encoded.sampler_state, n))

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device
