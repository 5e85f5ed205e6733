"""Write a `smolvla_small` checkpoint folder laid out like a lerobot-train `pretrained_model` folder (tests,
benchmarks); a base trained with `lerobot-train --policy.type=smolvla_small` has the same layout."""

from __future__ import annotations

from pathlib import Path

from ..pi05_small.checkpoint import write_small_checkpoint
from .configuration_smolvla_small import SmolVLASmallConfig
from .modeling_smolvla_small import SmolVLASmallPolicy
from .processor_smolvla_small import make_smolvla_small_pre_post_processors


def write_smolvla_small_checkpoint(out_dir: str | Path, camera_keys: list[str], state_dim: int, action_dim: int,
                                   image_size: int = 64, stats=None, seed: int = 0, **config_overrides) -> Path:
    """A randomly initialised `smolvla_small` (seeded), saved to `out_dir` (see `write_small_checkpoint`)."""
    return write_small_checkpoint(out_dir, SmolVLASmallConfig, SmolVLASmallPolicy,
                                  make_smolvla_small_pre_post_processors, camera_keys, state_dim, action_dim,
                                  image_size, stats, seed, resize_imgs_with_padding=(image_size, image_size),
                                  **config_overrides)
