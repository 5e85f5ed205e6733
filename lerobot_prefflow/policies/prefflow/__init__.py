"""The `prefflow` policy: a frozen pi05 guided by a trainable preference scorer."""

from ...guidance_config import GuidanceConfig
from .configuration_prefflow import PrefflowConfig

__all__ = ["GuidanceConfig", "PrefflowConfig"]
