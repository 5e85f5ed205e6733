"""`pi05_small`: LeRobot's `PI05Policy` with small towers.

Only construction changes. The prefix embedding, the prefix forward with its KV cache, `denoise_step`, the Euler
sampler, the training loss, the processors' conventions and the checkpoint format are LeRobot's own code, so
everything built and tested against `pi05_small` runs unchanged against a real pi05.
"""

import copy
import math

import torch
from torch import nn

from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from lerobot.policies.rtc.modeling_rtc import RTCProcessor

from .configuration_pi05_small import PI05_NUM_HEADS, PI05_NUM_KV_HEADS, PI05SmallConfig, SmallTowers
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


def build_small_towers(towers: nn.Module, config: SmallTowers) -> None:
    """Rebuild, in place and on the CPU, the two towers of an upstream `PaliGemmaWithExpertModel` that was
    constructed on the meta device, at the sizes of a `SmallTowers` config.

    Upstream's constructor sets every flag (precision, freezing, attention options) and builds both towers from
    hard-coded sizes (a 257 152-token vocabulary, a SO400M SigLIP). Running it on the meta device keeps all of it
    at no memory cost; here only the sizes change: the HF configs are upstream's own, copied, with the widths,
    depths and vocabulary replaced, and the towers are rebuilt with upstream's classes.
    """
    vlm = copy.deepcopy(towers.paligemma.config)
    vlm._vocab_size = VOCAB_SIZE  # noqa: SLF001
    vlm.image_token_index = VOCAB_SIZE
    text = vlm.text_config
    text.vocab_size = VOCAB_SIZE
    text.hidden_size = config.vlm_width
    text.intermediate_size = config.vlm_mlp_dim
    text.head_dim = config.head_dim
    text.num_hidden_layers = config.vlm_depth
    vision = vlm.vision_config
    vision.patch_size = config.vision_patch_size
    vision.hidden_size = config.vision_width
    vision.intermediate_size = config.vision_mlp_dim
    vision.num_hidden_layers = config.vision_depth
    vision.num_attention_heads = config.vision_num_heads
    # Image tokens are concatenated with language embeddings, so SigLIP projects to the VLM width.
    vision.projection_dim = config.vlm_width

    expert = copy.deepcopy(towers.gemma_expert.config)
    expert.vocab_size = VOCAB_SIZE
    expert.head_dim = config.head_dim
    expert.hidden_size = config.expert_width
    expert.intermediate_size = config.expert_mlp_dim
    expert.num_hidden_layers = config.vlm_depth
    if getattr(expert, "use_adarms", False):
        expert.adarms_cond_dim = config.expert_width
    for hf in (text, expert):
        if (hf.num_attention_heads, hf.num_key_value_heads) != (PI05_NUM_HEADS, PI05_NUM_KV_HEADS):
            raise ValueError(f"upstream's towers now use {hf.num_attention_heads} query / {hf.num_key_value_heads} "
                             f"KV heads; small towers assume {PI05_NUM_HEADS} / {PI05_NUM_KV_HEADS}.")

    with torch.device("cpu"):
        towers.paligemma = type(towers.paligemma)(config=vlm)
        gemma_expert = type(towers.gemma_expert)(config=expert)
    gemma_expert.model.embed_tokens = None  # as upstream: the expert reads embeddings, never token ids
    towers.gemma_expert = gemma_expert
    if getattr(config, "smooth_state_token_init", False):
        init_state_token_embeddings(towers.paligemma.model.language_model.embed_tokens.weight, state_token_ids())
    towers.to_bfloat16_for_selected_params(towers.precision)
    towers._set_requires_grad()  # noqa: SLF001  (upstream's own constructor step, rerun on the new towers)


def build_small_linears(model: nn.Module, shapes: dict[str, tuple[int, int]]) -> None:
    """Rebuild the named `nn.Linear` children of a model constructed on the meta device at the given (in, out)
    sizes; then refuse if anything upstream built is still on the meta device (a new width-dependent module)."""
    with torch.device("cpu"):
        for name, (fan_in, fan_out) in shapes.items():
            if getattr(model, name, None) is not None:
                setattr(model, name, nn.Linear(fan_in, fan_out))
    left = [name for name, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if left:
        raise RuntimeError(
            f"{type(model).__mro__[1].__name__}.__init__ now builds {sorted({n.split('.')[0] for n in left})} "
            f"from its variant widths, which {type(model).__name__} does not resize yet. Add them to its "
            "`build_small_linears` call (tests/test_pi05_small_upstream.py shows which)."
        )


class SmallPI05Pytorch(PI05Pytorch):
    """`PI05Pytorch` at small sizes. Upstream's constructor runs as it is, on the meta device; then only what
    its hard-coded widths built is rebuilt (`build_small_towers`, `build_small_linears`). Every method is pi05's.
    """

    def __init__(self, config: PI05SmallConfig, rtc_processor: RTCProcessor | None = None):
        with torch.device("meta"):
            super().__init__(config, rtc_processor=rtc_processor)
        build_small_towers(self.paligemma_with_expert, config)
        width, vlm_width = config.expert_width, config.vlm_width
        build_small_linears(self, {
            "action_in_proj": (config.max_action_dim, width),
            "action_out_proj": (width, config.max_action_dim),
            "time_mlp_in": (width, width),
            "time_mlp_out": (width, width),
            "proprio_history_proj": (config.max_state_dim, vlm_width),
        })


class PI05SmallPolicy(PI05Policy):
    """`PI05Policy` built around `SmallPI05Pytorch` (upstream's `model_class` hook). Loading, saving, sampling and
    training are pi05's."""

    config_class = PI05SmallConfig
    name = "pi05_small"
    model_class = SmallPI05Pytorch
    # Our checkpoints are LeRobot state dicts saved by `save_pretrained`, not OpenPI conversions: LeRobot's strict
    # native loader (no OpenPI key remapping, no banner on stdout, no random model when loading fails).
    use_native_pretrained_loader = True

    def _preprocess_images(self, batch: dict[str, torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """pi05's preprocessing, then (training only) camera dropout: drop every camera of a sample at once."""
        images, img_masks = super()._preprocess_images(batch)
        p = self.config.camera_dropout
        if not (self.training and p > 0.0):
            return images, img_masks
        keep = torch.rand(img_masks[0].shape[0], device=img_masks[0].device) >= p
        images = [torch.where(keep[:, None, None, None], img, torch.full_like(img, -1.0)) for img in images]
        return images, [mask & keep for mask in img_masks]
