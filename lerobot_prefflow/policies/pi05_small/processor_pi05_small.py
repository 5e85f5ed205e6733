"""Processors of `pi05_small`: pi05's own pipeline with a tokenizer built in code instead of PaliGemma's.

The step order, the normaliser (quantiles), the state-to-prompt discretisation and the step names are pi05's,
so lerobot-train's processor overrides (keyed by step name) apply exactly as they do for pi05.
"""

from dataclasses import dataclass
from typing import Any

import torch

from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from ..feature_check import FeatureCheckProcessorStep
from .configuration_pi05_small import PI05SmallConfig
from .tokenizer import build_prompt_tokenizer, tag_state_bins


@ProcessorStepRegistry.register(name="pi05_small_tokenizer_processor")
@dataclass
class LocalPromptTokenizerProcessorStep(TokenizerProcessorStep):
    """LeRobot's `TokenizerProcessorStep` using the built-in prompt tokenizer (see `tokenizer.py`).

    The tokenizer is rebuilt from code when the pipeline is reloaded, so a saved `pi05_small` checkpoint needs no
    tokenizer files and no Hub access. The state bins of pi05's prompt are tokenised as dimension-tagged tokens.
    """

    def __post_init__(self):
        if self.tokenizer is None and self.tokenizer_name is None:
            self.tokenizer = build_prompt_tokenizer()
        super().__post_init__()

    def _tokenize_text(self, text: str | list[str]) -> dict[str, torch.Tensor]:
        texts = [text] if isinstance(text, str) else list(text)
        return super()._tokenize_text([tag_state_bins(t) for t in texts])

    def save_artifacts(self, save_directory) -> dict[str, str]:
        """Nothing: the tokenizer is rebuilt from code on load (LeRobot 0.7 would save it as a `tokenizer/`
        folder that a copy of the checkpoint's files alone then misses)."""
        return {}


def relative_actions_step(config) -> RelativeActionsProcessorStep:
    """The relative-actions step as pi05's and pi0's pipelines build it (off unless `use_relative_actions`)."""
    return RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )


def make_pi05_small_pre_post_processors(
    config: PI05SmallConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """pi05's pre/post-processors (see `make_pi05_pre_post_processors`) with the local tokenizer."""
    relative_step = relative_actions_step(config)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        FeatureCheckProcessorStep.from_features(config.input_features),  # a state of another schema: a clear error
        steps.add_batch_dim,
        relative_step,
        steps.normalize,  # must precede the state discretisation, which expects states in [-1, 1]
        Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim),
        LocalPromptTokenizerProcessorStep(
            max_length=config.tokenizer_max_length, padding_side="right", padding="max_length"
        ),
        steps.to_device,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps,
                                           output_steps=absolute_output_steps(steps, config, relative_step))


def absolute_output_steps(steps, config, relative_step) -> list[ProcessorStep]:
    """pi05's and pi0's output pipeline: unnormalise, back to absolute actions, to the CPU."""
    return [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        steps.to_cpu,
    ]
