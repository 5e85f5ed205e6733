"""Configuration of `smolvla_small`: LeRobot's SmolVLA on a small VLM built in code (no Hub download).

Everything but the VLM's size is inherited from `SmolVLAConfig` (flow-matching time law, chunking, KV cache,
cross-attention layout, normalisation, optimiser preset). The VLM is described by plain width/depth fields;
`__post_init__` writes the matching local VLM folder (`local_vlm.py`) and points `vlm_model_name` at it, so a
saved checkpoint reloads on any machine.
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from ..pi05_small.configuration_pi05_small import SmallTraining
from .local_vlm import VLMSpec, materialize_vlm


@PreTrainedConfig.register_subclass("smolvla_small")
@dataclass
class SmolVLASmallConfig(SmallTraining, SmolVLAConfig):
    # SmolVLM text tower (the prefix; SmolVLA keeps its first `num_vlm_layers` layers).
    vlm_width: int = 64
    vlm_depth: int = 4
    vlm_mlp_dim: int = 128
    vlm_heads: int = 4
    vlm_kv_heads: int = 2
    head_dim: int = 16
    # Vision tower; its image side is `resize_imgs_with_padding`'s.
    vision_width: int = 32
    vision_depth: int = 1
    vision_mlp_dim: int = 64
    vision_heads: int = 2
    vision_patch_size: int = 16
    pixel_shuffle: int = 2
    vocab_size: int | None = None  # None: the built-in tokenizer's

    resize_imgs_with_padding: tuple[int, int] = (64, 64)
    num_vlm_layers: int = 4
    expert_width_multiplier: float = 0.5

    def __post_init__(self):
        super().__post_init__()
        side = self.resize_imgs_with_padding[0]
        if self.resize_imgs_with_padding[0] != self.resize_imgs_with_padding[1]:
            raise ValueError(f"smolvla_small: images must be square, got resize_imgs_with_padding="
                             f"{self.resize_imgs_with_padding}.")
        if side % (self.vision_patch_size * self.pixel_shuffle):
            raise ValueError(f"smolvla_small: the image side {side} must be a multiple of vision_patch_size × "
                             f"pixel_shuffle = {self.vision_patch_size * self.pixel_shuffle}.")
        if self.vlm_heads % self.vlm_kv_heads:
            raise ValueError(f"smolvla_small: vlm_heads ({self.vlm_heads}) must be a multiple of vlm_kv_heads "
                             f"({self.vlm_kv_heads}).")
        self.vlm_model_name = str(materialize_vlm(self.vlm_spec()))

    def vlm_spec(self) -> VLMSpec:
        return VLMSpec(text_width=self.vlm_width, text_depth=self.vlm_depth, text_mlp_dim=self.vlm_mlp_dim,
                       text_heads=self.vlm_heads, text_kv_heads=self.vlm_kv_heads, head_dim=self.head_dim,
                       vision_width=self.vision_width, vision_depth=self.vision_depth,
                       vision_mlp_dim=self.vision_mlp_dim, vision_heads=self.vision_heads,
                       patch_size=self.vision_patch_size, image_size=self.resize_imgs_with_padding[0],
                       scale_factor=self.pixel_shuffle, vocab_size=self.vocab_size)
