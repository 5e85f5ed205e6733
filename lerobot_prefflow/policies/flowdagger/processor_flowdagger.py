"""Processors of `flowdagger`: exactly `prefflow`'s, i.e. the frozen base's own saved pipeline (its statistics,
never the training dataset's) plus the step that normalises the pairs' chunks with the base's action statistics
(see `policies/prefflow/processor_prefflow.py`). The steering network and its inversion targets live in the same
normalised action coordinates as the base's sampler, so nothing here is specific to FlowDAgger."""

from __future__ import annotations

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from ..prefflow.processor_prefflow import make_prefflow_pre_post_processors
from .configuration_flowdagger import FlowDAggerConfig


def make_flowdagger_pre_post_processors(
    config: FlowDAggerConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The base's processors wrapped as prefflow wraps them (it reads only `base_path`, `base_revision` and
    `validate_features` of the config). `dataset_stats` is ignored on purpose: the base's statistics rule."""
    return make_prefflow_pre_post_processors(config, dataset_stats)
