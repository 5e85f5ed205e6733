"""A preprocessor step that refuses observations of another schema before the policy sees them.

LeRobot's normaliser meets a state of the wrong size as a bare tensor error (`The size of tensor a (7) must match
the size of tensor b (10)`), raised inside the first inference step. This step runs first in every pipeline this
project builds (the small bases' and prefflow's), compares the observation's state with the features the policy
was trained on, and names both feature sets and the fix. It changes nothing it passes through.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry, RenameObservationsProcessorStep

FEATURE_CHECK_STEP = "prefflow_feature_check"


class FeatureMismatchError(ValueError):
    """An observation whose state does not have the shape the policy was trained on."""


def _shape(value: Any) -> tuple[int, ...] | None:
    shape = getattr(value, "shape", None)
    return tuple(int(d) for d in shape) if shape is not None else None


@ProcessorStepRegistry.register(name=FEATURE_CHECK_STEP)
@dataclass
class FeatureCheckProcessorStep(ObservationProcessorStep):
    """Check every observation's state features against the policy's (name → shape without the batch dim)."""

    expected: dict[str, list[int]] = field(default_factory=dict)  # STATE features; visual ones listed for the message
    visual: dict[str, list[int]] = field(default_factory=dict)

    @classmethod
    def from_features(cls, features: dict[str, PolicyFeature]) -> FeatureCheckProcessorStep:
        return cls(expected={k: list(f.shape) for k, f in features.items() if f.type is FeatureType.STATE},
                   visual={k: list(f.shape) for k, f in features.items() if f.type is FeatureType.VISUAL})

    def observation(self, observation):
        for key, shape in self.expected.items():
            if key not in observation:
                continue  # LeRobot's own checks cover missing features; the mismatch below is what it leaves bare
            got = _shape(observation[key])
            if got is not None and got[-len(shape):] != tuple(shape):
                raise FeatureMismatchError(self._message(observation, key, got))
        return observation

    def _message(self, observation: dict, key: str, got: tuple[int, ...]) -> str:
        policy = {**{k: tuple(v) for k, v in self.expected.items()}, **{k: tuple(v) for k, v in self.visual.items()}}
        given = {k: _shape(v) for k, v in observation.items() if k.startswith("observation.") and _shape(v)}
        return (f"The policy was trained on {key} of shape {tuple(self.expected[key])}, but the robot or env gives "
                f"{got} (with the batch dim). The policy reads {policy}; this observation has {given}. The base "
                "was trained on another observation schema: deploy a base trained on data from this robot or env "
                "(the shipped simulation bases read sim v4's 7-value state x.pos … z.vel), or retrain it on such "
                "data (README, 'The same LeRobot commands in simulation').")

    def get_config(self) -> dict[str, Any]:
        return {"expected": self.expected, "visual": self.visual}

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        return features


def insert_feature_check(steps: list, check: FeatureCheckProcessorStep) -> list:
    """Put `check` right after the pipeline's rename step (so `--rename_map` applies first), once."""
    if any(isinstance(s, FeatureCheckProcessorStep) for s in steps):
        return steps
    at = next((i + 1 for i, s in enumerate(steps) if isinstance(s, RenameObservationsProcessorStep)), 0)
    steps.insert(at, check)
    return steps
