"""Processors of `prefflow_temporal`: exactly `prefflow`'s (the architecture differs only inside the scorer)."""

from __future__ import annotations

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from ..prefflow.processor_prefflow import make_prefflow_pre_post_processors
from .configuration_prefflow_temporal import PrefflowTemporalConfig


def make_prefflow_temporal_pre_post_processors(
    config: PrefflowTemporalConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """prefflow's processors; `dataset_stats` is ignored on purpose: the base's statistics rule."""
    return make_prefflow_pre_post_processors(config, dataset_stats)
