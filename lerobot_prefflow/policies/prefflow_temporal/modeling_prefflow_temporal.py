"""`prefflow_temporal`: `PrefflowPolicy` unchanged; its config's type makes the scorer self-attend over the K steps
(`PrefflowConfig.temporal_self_attention`). The class exists so that LeRobot's factory finds a policy for the type."""

from __future__ import annotations

from ..prefflow.modeling_prefflow import PrefflowPolicy
from .configuration_prefflow_temporal import PrefflowTemporalConfig


class PrefflowTemporalPolicy(PrefflowPolicy):
    """PreferenceFlow whose scorer adds self-attention among the K scored action steps (an ablation)."""

    config_class = PrefflowTemporalConfig
    name = "prefflow_temporal"
