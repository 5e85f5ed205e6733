"""Processors of `pi0_small`: pi0's pipeline (`make_pi0_pre_post_processors`, same step order and names) with the
prompt tokenizer built in code (`pi05_small`'s) instead of PaliGemma's, so nothing is downloaded."""

from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.processor import (
    ProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from ..feature_check import FeatureCheckProcessorStep
from ..pi05_small.processor_pi05_small import (
    LocalPromptTokenizerProcessorStep,
    absolute_output_steps,
    relative_actions_step,
)
from .configuration_pi0_small import PI0SmallConfig


def make_pi0_small_pre_post_processors(config: PI0SmallConfig, dataset_stats=None):
    relative_step = relative_actions_step(config)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        FeatureCheckProcessorStep.from_features(config.input_features),
        steps.add_batch_dim,
        Pi0NewLineProcessor(),
        LocalPromptTokenizerProcessorStep(max_length=config.tokenizer_max_length, padding_side="right",
                                          padding="max_length"),
        steps.to_device,
        relative_step,
        steps.normalize,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps,
                                           output_steps=absolute_output_steps(steps, config, relative_step))
