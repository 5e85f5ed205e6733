"""The frozen base as every policy here holds it (`prefflow`, `qgf`, `flowdagger`): found, fingerprinted, loaded,
verified and kept outside the module tree, with its backbone adapter and the shape checks against the config and
the pairs dataset. One copy, so the three policies refuse the same bases with the same messages.

Outside the module tree means: not a submodule, so its weights are never optimised, clipped, moved into train
mode or written into a checkpoint; `_apply` still moves it with `.to(device)`.
"""

from __future__ import annotations

import builtins
import logging
from pathlib import Path

from lerobot.policies.pretrained import PreTrainedPolicy, T
from lerobot.utils.constants import ACTION

from ..backbones.registry import make_backbone
from ..base import (
    BASE_WEIGHTS,
    BaseResolutionError,
    ResolvedBase,
    fingerprint_mismatch_message,
    fingerprint_weights,
    load_frozen_base,
    resolve_base,
)
from ..data.schema import check_pairs_features, check_pairs_offset

logger = logging.getLogger(__name__)


class FrozenBaseMixin:
    """Mixed in before `PreTrainedPolicy` by a policy whose config has `base_path`, `base_revision`,
    `base_fingerprint`, `allow_base_mismatch`, `feature_source`, `scored_steps`, `scored_offset` and
    `n_action_steps`. Sets `self.backbone` (the base in `euler_integrate`'s time) and `self.base`."""

    def attach_frozen_base(self, config, trained_part: str = "scorer") -> tuple[ResolvedBase, str]:
        """Resolve, fingerprint, load and verify `config.base_path`; returns it resolved and its fingerprint.

        The fingerprint is recorded in `config` when the trained part (`trained_part`, named in the error) is
        created; afterwards a base with other weights is refused before its weights load, unless
        `allow_base_mismatch`.
        """
        resolved = resolve_base(config.base_path, config.base_revision)
        fingerprint = fingerprint_weights(resolved.path / BASE_WEIGHTS)
        if config.base_fingerprint is None:
            config.base_fingerprint = fingerprint
        elif config.base_fingerprint != fingerprint:
            message = fingerprint_mismatch_message(config.base_fingerprint, fingerprint, config.base_path,
                                                   config.base_revision)
            if not config.allow_base_mismatch:
                raise BaseResolutionError(message.replace("this scorer", f"this {trained_part}"))
            logger.warning("%s Continuing because allow_base_mismatch=true.", message)
        base = load_frozen_base(resolved, device=config.device)
        object.__setattr__(self, "_frozen_base", base)  # not a submodule: no parameters, no state_dict entries
        self.backbone = make_backbone(base, config.feature_source)  # in euler_integrate's time
        return resolved, fingerprint

    def check_base_shapes(self, config, dataset_meta=None) -> None:
        """The config, the base and the training data agree: the scored window [o, o + K) and `n_action_steps`
        fit the base's chunk, the dataset's actions have the base's dims, and a pairs dataset was converted with
        this K and offset."""
        name, chunk, action_dim = config.type, self.backbone.chunk_size, self.backbone.action_dim
        k, offset = config.scored_steps, config.scored_offset
        if offset + k > chunk:
            raise ValueError(f"{name}: the scored window [scored_offset, scored_offset + K) = [{offset}, {offset + k}) "
                             f"is larger than the base's chunk ({chunk} steps). Use scored_offset + K ≤ {chunk}.")
        if config.n_action_steps > chunk:
            raise ValueError(f"{name}: `n_action_steps` ({config.n_action_steps}) exceeds the base's chunk ({chunk}).")
        if ACTION in config.output_features and config.output_features[ACTION].shape[0] != action_dim:
            raise ValueError(f"{name}: the dataset's actions have {config.output_features[ACTION].shape[0]} dims but "
                             f"the base acts in {action_dim}. Convert takeovers recorded on the base's robot (same "
                             "action space).")
        if dataset_meta is not None:
            check_pairs_features(dataset_meta.features, k, action_dim)
            check_pairs_offset(Path(dataset_meta.root), offset)

    @property
    def base(self) -> PreTrainedPolicy:
        return self._frozen_base

    def _apply(self, fn, recurse=True):
        # `.to(device)` must move the (unregistered) base too.
        super()._apply(fn, recurse)
        base = self.__dict__.get("_frozen_base")
        if base is not None:
            base._apply(fn, recurse)
        return self

    @classmethod
    def from_pretrained(cls: builtins.type[T], pretrained_name_or_path: str | Path, *, strict: bool = True,
                        **kwargs) -> T:
        """LeRobot's loader, strict by default: a checkpoint must hold every trained tensor (and nothing else)."""
        return super().from_pretrained(pretrained_name_or_path, strict=strict, **kwargs)
