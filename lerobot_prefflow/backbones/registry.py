"""Which `FlowBackbone` adapter serves which base policy type.

Keyed by LeRobot policy type. A type not listed whose config subclasses a supported family's config (a user's
own pi05 variant, say) is served by that family's adapter. Only configs are imported here, so the base check
stays cheap; the adapter module (which imports the policy's model code) is imported when a backbone is built.
"""

from __future__ import annotations

import importlib

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from .protocol import as_noise_at_1

# family → (its config class, the adapter as "module:class" under lerobot_prefflow.backbones)
FAMILIES: dict[str, tuple[type, str]] = {
    "pi05": (PI05Config, "pi05:PI05Backbone"),
    "pi0": (PI0Config, "pi0:PI0Backbone"),
    "smolvla": (SmolVLAConfig, "smolvla:SmolVLABackbone"),
}
# policy type → family: LeRobot's own types and this package's small variants of them.
BACKBONE_BY_TYPE: dict[str, str] = {
    "pi05": "pi05", "pi05_small": "pi05",
    "pi0": "pi0", "pi0_small": "pi0",
    "smolvla": "smolvla", "smolvla_small": "smolvla",
}
SUPPORTED_TYPES: tuple[str, ...] = tuple(BACKBONE_BY_TYPE)


def backbone_family(config: PreTrainedConfig) -> str | None:
    """The adapter family of a base config, or None when no adapter guides it."""
    family = BACKBONE_BY_TYPE.get(config.type)
    if family is not None and isinstance(config, FAMILIES[family][0]):
        return family
    for name, (config_class, _) in FAMILIES.items():
        if isinstance(config, config_class):
            return name
    return None


def make_backbone(policy, feature_source: str = "prefix_hidden_states"):
    """The `FlowBackbone` adapter over a loaded base policy, in LeRobot's `euler_integrate` time (the one place a
    time convention is adapted: `protocol.as_noise_at_1`; every adapter so far already samples in it)."""
    family = backbone_family(policy.config)
    if family is None:
        raise TypeError(f"No PreferenceFlow backbone for a `{policy.config.type}` policy; supported: "
                        f"{', '.join(SUPPORTED_TYPES)}.")
    module_name, class_name = FAMILIES[family][1].split(":")
    module = importlib.import_module(f"{__package__}.{module_name}")
    return as_noise_at_1(getattr(module, class_name)(policy, feature_source))
