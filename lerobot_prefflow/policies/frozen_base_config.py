"""What the configs of the policies on a frozen base share (`prefflow`, `qgf`, `flowdagger`; their models share
`frozen_base.FrozenBaseMixin`): the base is required, the pairs' training-only columns are never deployment
inputs, and a pairs-dataset frame already carries its chunks. Light on purpose: LeRobot's plugin discovery
imports every config."""

from __future__ import annotations

from ..data.schema import TRAINING_ONLY_PREFIX


class FrozenBaseConfigMixin:
    """Mixed in before `PreTrainedConfig` by a config with a `base_path` field."""

    def validate_features(self) -> None:
        if not self.base_path:
            raise ValueError(f"{self.type} needs a frozen base policy: pass `--policy.base_path=<pi05, pi0 or SmolVLA "
                             "checkpoint folder or Hub id>`.")
        self.drop_training_only_features()

    def drop_training_only_features(self) -> None:
        """Keep only what a deployed policy observes in `input_features`: lerobot-train lists every dataset column,
        the pairs' `observation.prefflow.*` ones included, but LeRobot 0.7 admits a checkpoint to a simulator
        (`lerobot.envs.utils.validate_checkpoint`) or the policy server only if every input feature is provided."""
        if self.input_features:
            self.input_features = {k: v for k, v in self.input_features.items()
                                   if not k.startswith(TRAINING_ONLY_PREFIX)}

    # Each pairs-dataset frame already carries its chunks (see lerobot_prefflow.data.schema): no windowing.
    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None
