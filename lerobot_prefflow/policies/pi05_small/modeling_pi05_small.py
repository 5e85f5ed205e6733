"""`pi05_small`: LeRobot's `PI05Policy` with small towers.

Only construction changes. The prefix embedding, the prefix forward with its KV cache, `denoise_step`, the Euler
sampler, the training loss, the processors' conventions and the checkpoint format are LeRobot's own code, so
everything built and tested against `pi05_small` runs unchanged against a real pi05.
"""

import math

import torch
from torch import nn

from lerobot.policies.pi05.modeling_pi05 import PaliGemmaWithExpertModel, PI05Policy, PI05Pytorch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.utils.import_utils import require_package

from .configuration_pi05_small import PI05_NUM_HEADS, PI05_NUM_KV_HEADS, PI05SmallConfig
from .tokenizer import VOCAB_SIZE, state_token_ids

@torch.no_grad()
def init_state_token_embeddings(weight: torch.Tensor, token_ids: list[list[int]], std: float = 0.02) -> None:
    """Initialise the ``<s{d}_{b}>`` state tokens (see `tokenizer.py`) in place: value code + dimension code.

    Real pi05 inherits meaningful number embeddings from pretraining. Here each row starts as a sinusoidal code of
    the bin's value in [-1, 1] (neighbouring bins get neighbouring embeddings, and the lowest frequency, a quarter
    period over [-1, 1], is monotonic in the value, so a linear read-out of the state exists at initialisation)
    plus a fixed random code of the dimension d (so attention can find a dimension by content, not only by
    position). The rows stay trainable.
    """
    width = weight.shape[1]
    n_bins = len(token_ids[0])
    n_freq = width // 2
    value = torch.linspace(-1, 1, n_bins, dtype=torch.float64)[:, None]
    freq = (math.pi / 2) * 128.0 ** (torch.arange(n_freq, dtype=torch.float64) / max(n_freq - 1, 1))
    value_code = torch.zeros(n_bins, width, dtype=torch.float64)
    value_code[:, 0 : 2 * n_freq : 2] = torch.sin(value * freq)
    value_code[:, 1 : 2 * n_freq : 2] = torch.cos(value * freq)
    generator = torch.Generator().manual_seed(0)
    for d, ids in enumerate(token_ids):
        dim_code = torch.randn(width, generator=generator, dtype=torch.float64)
        weight[ids] = ((value_code * math.sqrt(2.0) + dim_code) * std / math.sqrt(2.0)).to(weight.dtype)


class SmallPaliGemmaWithExpertModel(PaliGemmaWithExpertModel):
    """`PaliGemmaWithExpertModel` with widths, depths, SigLIP size and vocabulary read from a `SmallTowers` config.

    pi05's expert is conditioned on time by adaRMS (`expert_adarms=True`); pi0's is not (`pi0_small` passes False;
    pi0's and pi05's `PaliGemmaWithExpertModel` are the same code in LeRobot 0.6).
    """

    def __init__(self, config: PI05SmallConfig, expert_adarms: bool = True):
        nn.Module.__init__(self)
        from transformers.models.auto import CONFIG_MAPPING

        from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM

        self.freeze_vision_encoder = config.freeze_vision_encoder
        self.train_expert_only = config.train_expert_only

        vlm = CONFIG_MAPPING["paligemma"]()
        vlm._vocab_size = VOCAB_SIZE  # noqa: SLF001
        vlm.image_token_index = VOCAB_SIZE
        text = vlm.text_config
        text.hidden_size = config.vlm_width
        text.intermediate_size = config.vlm_mlp_dim
        text.num_attention_heads = PI05_NUM_HEADS
        text.num_key_value_heads = PI05_NUM_KV_HEADS
        text.head_dim = config.head_dim
        text.num_hidden_layers = config.vlm_depth
        text.hidden_activation = "gelu_pytorch_tanh"
        text.dtype = "float32"
        text.vocab_size = VOCAB_SIZE
        text.use_adarms = False
        text.adarms_cond_dim = None
        vision = vlm.vision_config
        vision.image_size = config.image_resolution[0]
        vision.patch_size = config.vision_patch_size
        vision.hidden_size = config.vision_width
        vision.intermediate_size = config.vision_mlp_dim
        vision.num_hidden_layers = config.vision_depth
        vision.num_attention_heads = config.vision_num_heads
        # Image tokens are concatenated with language embeddings, so SigLIP projects to the VLM width.
        vision.projection_dim = config.vlm_width
        vision.projector_hidden_act = "gelu_fast"
        vision.dtype = "float32"

        expert = CONFIG_MAPPING["gemma"](
            head_dim=config.head_dim,
            hidden_size=config.expert_width,
            intermediate_size=config.expert_mlp_dim,
            num_attention_heads=PI05_NUM_HEADS,
            num_hidden_layers=config.vlm_depth,
            num_key_value_heads=PI05_NUM_KV_HEADS,
            vocab_size=VOCAB_SIZE,
            hidden_activation="gelu_pytorch_tanh",
            dtype="float32",
            use_adarms=expert_adarms,
            adarms_cond_dim=config.expert_width if expert_adarms else None,
        )

        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm)
        self.gemma_expert = PiGemmaForCausalLM(config=expert)
        self.gemma_expert.model.embed_tokens = None
        if getattr(config, "smooth_state_token_init", False):
            init_state_token_embeddings(self.paligemma.model.language_model.embed_tokens.weight, state_token_ids())

        self.to_bfloat16_for_selected_params(config.dtype)
        self._set_requires_grad()


class SmallPI05Pytorch(PI05Pytorch):
    """`PI05Pytorch` whose backbone is `SmallPaliGemmaWithExpertModel`; every method is inherited."""

    def __init__(self, config: PI05SmallConfig, rtc_processor: RTCProcessor | None = None):
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        if config.image_resolution[0] != config.image_resolution[1]:
            raise ValueError(f"pi05 expects square images, got image_resolution={config.image_resolution}.")

        self.paligemma_with_expert = SmallPaliGemmaWithExpertModel(config)
        self.action_in_proj = nn.Linear(config.max_action_dim, config.expert_width)
        self.action_out_proj = nn.Linear(config.expert_width, config.max_action_dim)
        self.time_mlp_in = nn.Linear(config.expert_width, config.expert_width)
        self.time_mlp_out = nn.Linear(config.expert_width, config.expert_width)
        self.gradient_checkpointing_enabled = False
        if config.compile_model:
            torch.set_float32_matmul_precision("high")
            self.sample_actions = torch.compile(self.sample_actions, mode=config.compile_mode)
            self.forward = torch.compile(self.forward, mode=config.compile_mode)


class PI05SmallPolicy(PI05Policy):
    """`PI05Policy` built around `SmallPI05Pytorch`. Loading, saving, sampling and training are pi05's."""

    config_class = PI05SmallConfig
    name = "pi05_small"

    def __init__(self, config: PI05SmallConfig, **kwargs):
        require_package("transformers", extra="pi")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = SmallPI05Pytorch(config, rtc_processor=self.rtc_processor)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.reset()

    def _preprocess_images(self, batch: dict[str, torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """pi05's preprocessing, then (training only) camera dropout: drop every camera of a sample at once."""
        images, img_masks = super()._preprocess_images(batch)
        p = self.config.camera_dropout
        if not (self.training and p > 0.0):
            return images, img_masks
        keep = torch.rand(img_masks[0].shape[0], device=img_masks[0].device) >= p
        images = [torch.where(keep[:, None, None, None], img, torch.full_like(img, -1.0)) for img in images]
        return images, [mask & keep for mask in img_masks]
