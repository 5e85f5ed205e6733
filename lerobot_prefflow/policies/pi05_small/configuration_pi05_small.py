"""Configuration of `pi05_small`: LeRobot's pi05 at a size that trains on a laptop CPU in minutes.

Everything that is not a width or a depth is inherited from `PI05Config` (flow-matching time law, chunking,
normalisation, optimiser preset), so a `pi05_small` checkpoint behaves like a `pi05` one in every code path that
reads the config. The real pi05 reads its widths from the named variants `gemma_2b` / `gemma_300m`; here the
widths are plain fields.
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

# pi05's joint prefix/suffix attention reshapes its output with a hard-coded `1 * 8 * head_dim`
# (lerobot/policies/pi05/modeling_pi05.py, compute_layer_complete), so both towers must keep 8 query heads and
# one KV head; widths and head_dim are free.
PI05_NUM_HEADS = 8
PI05_NUM_KV_HEADS = 1


@dataclass
class SmallTraining:
    """A small model trains at a far higher learning rate than the real one. Listed first among a config's bases,
    so that these defaults win over the upstream config's."""

    optimizer_lr: float = 1e-3
    scheduler_warmup_steps: int = 100
    scheduler_decay_steps: int = 3_000
    scheduler_decay_lr: float = 1e-4


@dataclass
class SmallTowers:
    """The widths and depths of a small PaliGemma + Gemma expert (`SmallPaliGemmaWithExpertModel`), shared by
    `pi05_small` and `pi0_small` (both upstream policies build the same two towers)."""

    # Gemma VLM (prefix) tower.
    vlm_width: int = 64
    vlm_depth: int = 2
    vlm_mlp_dim: int = 128
    # Shared by both towers: the expert's keys are concatenated with the prefix KV cache.
    head_dim: int = 8
    # Action expert (suffix) tower; its depth must equal the VLM's (the layers run in lock-step).
    expert_width: int = 32
    expert_mlp_dim: int = 64
    # SigLIP vision tower.
    vision_width: int = 32
    vision_depth: int = 1
    vision_mlp_dim: int = 64
    vision_num_heads: int = 2
    vision_patch_size: int = 16

    def check_small_towers(self, kind: str) -> None:
        for name in ("vlm_width", "vlm_depth", "vlm_mlp_dim", "head_dim", "expert_width", "expert_mlp_dim",
                     "vision_width", "vision_depth", "vision_mlp_dim", "vision_num_heads",
                     "vision_patch_size", "tokenizer_max_length"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{kind}: `{name}` must be positive, got {getattr(self, name)}.")
        if self.vision_width % self.vision_num_heads:
            raise ValueError(
                f"{kind}: `vision_width` ({self.vision_width}) must be divisible by `vision_num_heads` "
                f"({self.vision_num_heads})."
            )
        if self.image_resolution[0] % self.vision_patch_size:
            raise ValueError(
                f"{kind}: image side {self.image_resolution[0]} must be a multiple of `vision_patch_size` "
                f"({self.vision_patch_size})."
            )


@PreTrainedConfig.register_subclass("pi05_small")
@dataclass
class PI05SmallConfig(SmallTraining, PI05Config, SmallTowers):
    # Initialise the dimension-tagged state tokens with a code of the bin value and of the dimension (see
    # `init_state_token_embeddings`), standing in for the number embeddings real pi05 gets from pretraining.
    smooth_state_token_init: bool = True
    # Probability, per training sample, that every camera is masked out through pi05's own missing-camera path
    # (-1 images, mask False). A small base trained from scratch on a few demos otherwise steers by its images
    # alone and ignores the state tokens (docs/results.md §2b-§2c); inference always sees every camera.
    camera_dropout: float = 0.0

    # Smaller inputs than pi05's 224 px / 200 tokens.
    image_resolution: tuple[int, int] = (64, 64)
    tokenizer_max_length: int = 96

    def __post_init__(self):
        super().__post_init__()
        self.check_small_towers("pi05_small")
        if not 0.0 <= self.camera_dropout < 1.0:
            raise ValueError(f"pi05_small: `camera_dropout` must be in [0, 1), got {self.camera_dropout}.")
