"""`pi0_small`: LeRobot's `PI0Policy` with small towers.

Only construction changes (pi0's widths come from the fixed `gemma_2b` / `gemma_300m` variants and a hard-coded
SigLIP; `SmallPI0Pytorch` resizes them): prefix embedding, prefix forward with KV cache, `embed_suffix(state, x_t, t)`, `denoise_step`, the sampler,
the loss and the checkpoint format are pi0's own. tests/test_pi0_small_upstream.py guards the constructors.
"""

import torch

from lerobot.policies.pi0.modeling_pi0 import PI0Policy, PI0Pytorch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.utils.import_utils import require_package

from ..pi05_small.modeling_pi05_small import build_small_linears, build_small_towers
from .configuration_pi0_small import PI0SmallConfig


class SmallPI0Pytorch(PI0Pytorch):
    """`PI0Pytorch` at small sizes, built as `SmallPI05Pytorch` is: upstream's constructor on the meta device, then
    its towers (pi0's own `PaliGemmaWithExpertModel`, no adaRMS) and width-dependent projections rebuilt."""

    def __init__(self, config: PI0SmallConfig, rtc_processor: RTCProcessor | None = None):
        with torch.device("meta"):
            super().__init__(config, rtc_processor=rtc_processor)
        build_small_towers(self.paligemma_with_expert, config)
        width = config.expert_width
        build_small_linears(self, {
            "action_in_proj": (config.max_action_dim, width),
            "action_out_proj": (width, config.max_action_dim),
            "state_proj": (config.max_state_dim, width),
            "action_time_mlp_in": (2 * width, width),
            "action_time_mlp_out": (width, width),
        })


class PI0SmallPolicy(PI0Policy):
    """`PI0Policy` built around `SmallPI0Pytorch`. Loading, saving, sampling and training are pi0's."""

    config_class = PI0SmallConfig
    name = "pi0_small"

    def __init__(self, config: PI0SmallConfig, **kwargs):
        require_package("transformers", extra="pi")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = SmallPI0Pytorch(config, rtc_processor=self.rtc_processor)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.reset()
