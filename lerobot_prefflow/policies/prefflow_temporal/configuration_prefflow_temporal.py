"""Configuration of `prefflow_temporal`: the paper's temporal-self-attention ablation of the scorer.

PreferenceFlow's scorer reads each of the K action steps against the frozen context on its own, so a score cannot
lean on a chunk's global style (scorer.py). This ablation adds self-attention among the K step tokens before the
score heads. It is an architecture of the experiments, not a setting a user tunes, so it is its own policy type
(as the QGF critic is) instead of a `PrefflowConfig` field: every `PrefflowConfig` field keeps its meaning, and
the checkpoint's `type` records the architecture its weights need.
"""

from dataclasses import dataclass
from typing import ClassVar

from lerobot.configs import PreTrainedConfig

from ..prefflow.configuration_prefflow import PrefflowConfig


@PreTrainedConfig.register_subclass("prefflow_temporal")
@dataclass
class PrefflowTemporalConfig(PrefflowConfig):
    """`PrefflowConfig`'s fields (docs/flags.md) with a temporally self-attending scorer (`lerobot-train
    --policy.type=prefflow_temporal`; prefflow-bench's `temporal_sa` scorer variant)."""

    temporal_self_attention: ClassVar[bool] = True
