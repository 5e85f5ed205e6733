"""Processors of `qgf`: exactly `prefflow`'s (the frozen base's own pipeline plus the chunk normaliser), since the
critic reads the same frozen features and actions in the same normalised coordinates."""

from __future__ import annotations

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from ..prefflow.processor_prefflow import make_prefflow_pre_post_processors
from .configuration_qgf import QGFConfig


def make_qgf_pre_post_processors(
    config: QGFConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """prefflow's processors; `dataset_stats` is ignored on purpose: the base's statistics rule."""
    return make_prefflow_pre_post_processors(config, dataset_stats)
