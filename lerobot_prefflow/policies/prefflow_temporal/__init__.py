"""The `prefflow_temporal` ablation: prefflow with self-attention among the K scored action tokens."""

from .configuration_prefflow_temporal import PrefflowTemporalConfig

__all__ = ["PrefflowTemporalConfig"]
