"""`smolvla_small`: LeRobot's `SmolVLAPolicy`, unchanged, on the small VLM its config writes (`local_vlm.py`)."""

from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from .configuration_smolvla_small import SmolVLASmallConfig


class SmolVLASmallPolicy(SmolVLAPolicy):
    """`SmolVLAPolicy` registered under `smolvla_small`; construction, loading, sampling and training are SmolVLA's."""

    config_class = SmolVLASmallConfig
    name = "smolvla_small"
