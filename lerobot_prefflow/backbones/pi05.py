"""`FlowBackbone` over LeRobot's `PI05Policy` (pi05, pi05_small): its own `embed_prefix`, prefix forward and
`denoise_step`, called as `PI05Pytorch.sample_actions` calls them; nothing of pi05 is re-implemented."""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from .common import PolicyBackbone
from .protocol import EncodedObservation, FeatureSource


class PI05Backbone(PolicyBackbone):
    """`FlowBackbone` over a LeRobot `PI05Policy` (pi05 or pi05_small)."""

    policy_class = PI05Policy

    def __init__(self, policy, feature_source: FeatureSource = "prefix_hidden_states"):
        super().__init__(policy, feature_source)
        self.num_inference_steps = policy.config.num_inference_steps
        self.conditioning_dim = self.model.paligemma_with_expert.paligemma.config.text_config.hidden_size

    def _prefix_pass(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, object]:
        """The base's prefix embedding and prefix forward (as its `sample_actions`): input embeddings, last hidden
        states, pad mask, KV cache."""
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
        return embs, hidden, pad_masks, past_key_values

    def encode(self, batch: dict[str, Tensor]) -> EncodedObservation:
        """pi05's prefix pass (as in `PI05Pytorch.sample_actions`), keeping the tokens it discards."""
        embs, hidden, pad_masks, past_key_values = self._prefix_pass(batch)
        tokens, mask = self.select_features(embs, hidden, pad_masks)
        return EncodedObservation(tokens=tokens.to(torch.float32), mask=mask,
                                  sampler_state=(pad_masks, past_key_values))

    def velocity(self, encoded: EncodedObservation, x_t: Tensor, t: Tensor) -> Tensor:
        """v(x_t, t), shape (B, H, padded_action_dim), float32. pi05 clones the KV cache itself."""
        prefix_pad_masks, past_key_values = encoded.sampler_state
        return self.model.denoise_step(
            prefix_pad_masks=prefix_pad_masks, past_key_values=past_key_values, x_t=x_t, timestep=t
        )
