"""Processors of `smolvla_small`: SmolVLA's own pipeline (`make_smolvla_pre_post_processors`, same steps and
order) with its tokenizer step rebuilt from code, so a saved pipeline reloads on a machine that has never written
the local VLM folder (upstream's step would look that folder's path up again)."""

from dataclasses import dataclass

from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
from lerobot.processor import ProcessorStepRegistry, TokenizerProcessorStep

from ..feature_check import FeatureCheckProcessorStep, insert_feature_check

from .configuration_smolvla_small import SmolVLASmallConfig
from .local_vlm import build_tokenizer


@ProcessorStepRegistry.register(name="smolvla_small_tokenizer_processor")
@dataclass
class SmolVLASmallTokenizerProcessorStep(TokenizerProcessorStep):
    """LeRobot's `TokenizerProcessorStep` on the built-in tokenizer of `local_vlm.py` (saved without a name)."""

    def __post_init__(self):
        if self.tokenizer is None:
            self.tokenizer, self.tokenizer_name = build_tokenizer(), None
        super().__post_init__()

    def save_artifacts(self, save_directory) -> dict[str, str]:
        """Nothing: the tokenizer is rebuilt from code on load (see pi05_small's tokenizer step)."""
        return {}


def make_smolvla_small_pre_post_processors(config: SmolVLASmallConfig, dataset_stats=None):
    """SmolVLA's pre/post-processors with `SmolVLASmallTokenizerProcessorStep` in place of its tokenizer step."""
    pre, post = make_smolvla_pre_post_processors(config, dataset_stats=dataset_stats)
    for i, step in enumerate(pre.steps):
        if type(step) is TokenizerProcessorStep:
            pre.steps[i] = SmolVLASmallTokenizerProcessorStep(max_length=step.max_length, padding=step.padding,
                                                              padding_side=step.padding_side)
    insert_feature_check(pre.steps, FeatureCheckProcessorStep.from_features(config.input_features))
    return pre, post
