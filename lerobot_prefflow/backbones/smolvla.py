"""`FlowBackbone` over LeRobot's `SmolVLAPolicy` (smolvla, smolvla_small): its own `prepare_images`,
`prepare_state`, `embed_prefix` (state included), prefix forward and `denoise_step`, called as
`VLAFlowMatching.sample_actions` calls them.

SmolVLA's `denoise_step` appends the suffix K/V to the prefix cache and crops it back *in place*
(`past_key_values.crop(prefix_len)`). Guidance may call the velocity more than once per encoding (reranking,
gradients through the velocity, a failed step), and a crop on a cache that autograd or an exception left in
another state would corrupt every later step. So each velocity call runs on a copy of the cache
(`common.copy_cache`, a few MB at SmolVLA's real size): the encoding stays exactly what the prefix pass produced.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot.policies.common.vla_utils import make_att_2d_masks
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from .common import PolicyBackbone, copy_cache
from .protocol import EncodedObservation, FeatureSource


class SmolVLABackbone(PolicyBackbone):
    """`FlowBackbone` over a LeRobot `SmolVLAPolicy`."""

    policy_class = SmolVLAPolicy

    def __init__(self, policy: SmolVLAPolicy, feature_source: FeatureSource = "prefix_hidden_states"):
        super().__init__(policy, feature_source)
        if not policy.config.use_cache:
            raise ValueError("SmolVLABackbone needs the base's prefix KV cache (`use_cache=true`).")
        self.num_inference_steps = policy.config.num_steps
        self.conditioning_dim = self.model.vlm_with_expert.config.text_config.hidden_size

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
        tokens, mask = self.select_features(embs, hidden, pad_masks)
        return EncodedObservation(tokens=tokens.to(torch.float32), mask=mask.bool(),
                                  sampler_state=(pad_masks, past_key_values))

    def velocity(self, encoded: EncodedObservation, x_t: Tensor, t: Tensor) -> Tensor:
        """v(x_t, t), (B, H, padded_action_dim), from SmolVLA's `denoise_step` on a copy of the prefix cache."""
        prefix_pad_masks, past_key_values = encoded.sampler_state
        return self.model.denoise_step(prefix_pad_masks=prefix_pad_masks, past_key_values=copy_cache(past_key_values),
                                       x_t=x_t, timestep=t)
