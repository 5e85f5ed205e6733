"""Write a `pi05_small` checkpoint folder laid out exactly like a lerobot-train `pretrained_model` folder.

Used by the tests, the benchmarks and the simulated experiments to get a base without any download; a base trained
with `lerobot-train --policy.type=pi05_small` has the same layout.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lerobot.configs import FeatureType, PolicyFeature

from .configuration_pi05_small import PI05SmallConfig
from .modeling_pi05_small import PI05SmallPolicy
from .processor_pi05_small import make_pi05_small_pre_post_processors


def uniform_stats(low: float, high: float, dim: int) -> dict[str, np.ndarray]:
    """Statistics of a feature uniformly spread over [low, high] (all the keys LeRobot's normalisers read)."""
    span = high - low
    values = {
        "min": low, "max": high, "mean": (low + high) / 2, "std": span / 12**0.5,
        "q01": low + 0.01 * span, "q10": low + 0.1 * span, "q50": low + 0.5 * span,
        "q90": low + 0.9 * span, "q99": low + 0.99 * span,
    }
    return {k: np.full((dim,), v, dtype=np.float32) for k, v in values.items()}


def write_small_checkpoint(
    out_dir: str | Path,
    config_class: type,
    policy_class: type,
    make_processors,
    camera_keys: list[str],
    state_dim: int,
    action_dim: int,
    image_size: int = 64,
    stats: dict[str, dict[str, np.ndarray]] | None = None,
    seed: int = 0,
    **config_fields,
) -> Path:
    """Build a randomly initialised small policy (seeded) and save model, config and processors to `out_dir`.

    `config_fields` go to `config_class` with the camera, state and action features; stats default to
    uniform on [-1, 1] for the state and the action.
    """
    out_dir = Path(out_dir)
    torch.manual_seed(seed)
    features = {key: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for key in camera_keys}
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    config = config_class(
        device="cpu",
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        push_to_hub=False,
        **config_fields,
    )
    stats = stats or {
        "observation.state": uniform_stats(-1.0, 1.0, state_dim),
        "action": uniform_stats(-1.0, 1.0, action_dim),
    }
    policy = policy_class(config)
    pre, post = make_processors(config, dataset_stats=stats)
    policy.save_pretrained(out_dir)
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)
    return out_dir


def write_pi05_small_checkpoint(out_dir: str | Path, camera_keys: list[str], state_dim: int, action_dim: int,
                                image_size: int = 64, stats=None, seed: int = 0, **config_overrides) -> Path:
    """A randomly initialised `pi05_small` (seeded), saved to `out_dir` (see `write_small_checkpoint`)."""
    return write_small_checkpoint(out_dir, PI05SmallConfig, PI05SmallPolicy, make_pi05_small_pre_post_processors,
                                  camera_keys, state_dim, action_dim, image_size, stats, seed,
                                  image_resolution=(image_size, image_size), **config_overrides)
