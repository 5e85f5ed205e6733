"""Processors of `prefflow`: the frozen base's own saved pipeline, so observations and actions are normalised
exactly as the base was trained, plus one step that maps the pair chunks into the base's action coordinates.

lerobot-train and lerobot-eval override processor steps by registry name (`normalizer_processor`,
`unnormalizer_processor`, `device_processor`, `rename_observations_processor`) and, when fine-tuning from a
checkpoint, replace the normaliser's statistics with the training dataset's. The base's statistics must never be
replaced, so its (un)normaliser is kept under its own registry name and the standard names are identity steps
(prefflow's `normalization_mapping` is IDENTITY for every feature type).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)
from lerobot.utils.constants import ACTION

from ...base import load_base_processors, resolve_base
from ...data.schema import CHUNK_KEYS
from ..feature_check import FeatureCheckProcessorStep, insert_feature_check
from .configuration_prefflow import PrefflowConfig


@ProcessorStepRegistry.register(name="prefflow_base_normalizer")
@dataclass
class BaseNormalizerProcessorStep(NormalizerProcessorStep):
    """The frozen base's normaliser, under a name that lerobot-train's stats overrides do not reach."""


@ProcessorStepRegistry.register(name="prefflow_base_unnormalizer")
@dataclass
class BaseUnnormalizerProcessorStep(UnnormalizerProcessorStep):
    """The frozen base's action unnormaliser, under a name that lerobot-train's stats overrides do not reach."""


@ProcessorStepRegistry.register(name="prefflow_chunk_normalizer")
@dataclass
class ChunkNormalizerProcessorStep(NormalizerProcessorStep):
    """Normalise the pairs' human and robot chunks (K, A) with the base's *action* statistics."""

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        if not observation or not any(key in observation for key in CHUNK_KEYS):
            return transition
        new_transition = transition.copy()
        new_observation = dict(observation)
        for key in CHUNK_KEYS:
            if key in new_observation:
                chunk = torch.as_tensor(new_observation[key])
                new_observation[key] = self._apply_transform(chunk, ACTION, FeatureType.ACTION)
        new_transition[TransitionKey.OBSERVATION] = new_observation
        return new_transition


def _rebuild(step: Any, cls: type) -> Any:
    """A copy of a (un)normaliser step as `cls`, with the same features, modes and statistics."""
    new = cls(features=dict(step.features), norm_map=dict(step.norm_map), stats=None, device=step.device,
              eps=step.eps, normalize_observation_keys=step.normalize_observation_keys)
    new.load_state_dict(step.state_dict())
    return new


def make_prefflow_pre_post_processors(
    config: PrefflowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Wrap the base's processors. `dataset_stats` is ignored on purpose: the base's statistics rule."""
    config.validate_features()
    base_pre, base_post = load_base_processors(resolve_base(config.base_path, config.base_revision))

    pre_steps: list = [NormalizerProcessorStep(features={}, norm_map={})]  # overridable no-op
    found_normalizer = False
    for step in base_pre.steps:
        if type(step) is NormalizerProcessorStep:
            base_norm = _rebuild(step, BaseNormalizerProcessorStep)
            pre_steps.append(base_norm)
            action_feature = step.features.get(ACTION) or PolicyFeature(FeatureType.ACTION, (0,))
            chunk_norm = ChunkNormalizerProcessorStep(
                features={ACTION: action_feature}, norm_map=dict(step.norm_map), stats=None, device=step.device,
                eps=step.eps,
            )
            chunk_norm.load_state_dict({k: v for k, v in step.state_dict().items() if k.startswith(f"{ACTION}.")})
            pre_steps.append(chunk_norm)
            found_normalizer = True
        else:
            pre_steps.append(step)
    if not found_normalizer:
        raise ValueError(
            f"The base's preprocessor ({config.base_path}) has no `normalizer_processor` step, so its action "
            "statistics are unknown. Use a base checkpoint saved by lerobot-train."
        )
    # what the base was trained on, from its normaliser (a real pi05's pipeline has no check of its own)
    insert_feature_check(pre_steps, FeatureCheckProcessorStep.from_features(base_norm.features))

    post_steps: list = []
    for step in base_post.steps:
        post_steps.append(_rebuild(step, BaseUnnormalizerProcessorStep) if type(step) is UnnormalizerProcessorStep
                          else step)
    post_steps.insert(0, UnnormalizerProcessorStep(features={}, norm_map={}))  # overridable no-op

    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=pre_steps, name=base_pre.name, to_transition=batch_to_transition, to_output=transition_to_batch
    )
    post = PolicyProcessorPipeline[PolicyAction, PolicyAction](
        steps=post_steps, name=base_post.name,
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action,
    )
    return pre, post
