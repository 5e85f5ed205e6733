"""Processors of `smolvla_small`: SmolVLA's own pipeline; its tokenizer is read from the local VLM folder."""

from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

from .configuration_smolvla_small import SmolVLASmallConfig


def make_smolvla_small_pre_post_processors(config: SmolVLASmallConfig, dataset_stats=None):
    """SmolVLA's pre/post-processors (`make_smolvla_pre_post_processors`), as lerobot-train's factory names them."""
    return make_smolvla_pre_post_processors(config, dataset_stats=dataset_stats)
