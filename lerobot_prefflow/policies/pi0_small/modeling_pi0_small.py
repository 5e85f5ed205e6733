"""`pi0_small`: LeRobot's `PI0Policy` with small towers.

Only construction changes (pi0's widths come from the fixed `gemma_2b` / `gemma_300m` variants and a hard-coded
SigLIP): prefix embedding, prefix forward with KV cache, `embed_suffix(state, x_t, t)`, `denoise_step`, the sampler,
the loss and the checkpoint format are pi0's own. tests/test_pi0_small_upstream.py guards the constructors.
"""

import torch
from torch import nn

from lerobot.policies.pi0.modeling_pi0 import PI0Policy, PI0Pytorch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.utils.import_utils import require_package

from ..pi05_small.modeling_pi05_small import SmallPaliGemmaWithExpertModel
from .configuration_pi0_small import PI0SmallConfig


class SmallPI0Pytorch(PI0Pytorch):
    """`PI0Pytorch` whose towers are `SmallPaliGemmaWithExpertModel` (no adaRMS, as pi0); every method is pi0's."""

    def __init__(self, config: PI0SmallConfig, rtc_processor: RTCProcessor | None = None):
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        if config.image_resolution[0] != config.image_resolution[1]:
            raise ValueError(f"pi0 expects square images, got image_resolution={config.image_resolution}.")
        self.paligemma_with_expert = SmallPaliGemmaWithExpertModel(config, expert_adarms=False)
        width = config.expert_width
        self.action_in_proj = nn.Linear(config.max_action_dim, width)
        self.action_out_proj = nn.Linear(width, config.max_action_dim)
        self.state_proj = nn.Linear(config.max_state_dim, width)
        self.action_time_mlp_in = nn.Linear(2 * width, width)
        self.action_time_mlp_out = nn.Linear(width, width)
        self.gradient_checkpointing_enabled = False
        if config.compile_model:
            torch.set_float32_matmul_precision("high")
            self.sample_actions = torch.compile(self.sample_actions, mode=config.compile_mode)
            self.forward = torch.compile(self.forward, mode=config.compile_mode)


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
