"""Write a `smolvla_small` checkpoint folder laid out like a lerobot-train `pretrained_model` folder (tests,
benchmarks); a base trained with `lerobot-train --policy.type=smolvla_small` has the same layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lerobot.configs import FeatureType, PolicyFeature

from ..pi05_small.checkpoint import uniform_stats
from .configuration_smolvla_small import SmolVLASmallConfig
from .modeling_smolvla_small import SmolVLASmallPolicy
from .processor_smolvla_small import make_smolvla_small_pre_post_processors


def write_smolvla_small_checkpoint(
    out_dir: str | Path,
    camera_keys: list[str],
    state_dim: int,
    action_dim: int,
    image_size: int = 64,
    stats: dict[str, dict[str, np.ndarray]] | None = None,
    seed: int = 0,
    **config_overrides,
) -> Path:
    """Build a randomly initialised `smolvla_small` (seeded) and save model, config and processors to `out_dir`."""
    out_dir = Path(out_dir)
    torch.manual_seed(seed)
    features = {key: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for key in camera_keys}
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    config = SmolVLASmallConfig(
        device="cpu",
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        resize_imgs_with_padding=(image_size, image_size),
        push_to_hub=False,
        **config_overrides,
    )
    stats = stats or {
        "observation.state": uniform_stats(-1.0, 1.0, state_dim),
        "action": uniform_stats(-1.0, 1.0, action_dim),
    }
    policy = SmolVLASmallPolicy(config)
    pre, post = make_smolvla_small_pre_post_processors(config, dataset_stats=stats)
    policy.save_pretrained(out_dir)
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)
    return out_dir
