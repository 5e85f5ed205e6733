"""A policy of another observation schema is refused at its first observation, naming both feature sets, by a
step every pipeline of this project runs before LeRobot's normaliser (which would otherwise die on a bare
`The size of tensor a (7) must match the size of tensor b (10)`)."""

from __future__ import annotations

import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.processor import PolicyProcessorPipeline

from lerobot_prefflow.policies.feature_check import FEATURE_CHECK_STEP, FeatureCheckProcessorStep, FeatureMismatchError
from lerobot_prefflow.policies.pi05_small.configuration_pi05_small import PI05SmallConfig
from lerobot_prefflow.policies.pi05_small.processor_pi05_small import make_pi05_small_pre_post_processors

STATE_10 = {"observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.state": PolicyFeature(FeatureType.STATE, (10,))}


def _stats(dim: int) -> dict:
    q = {"q01": -torch.ones(dim), "q99": torch.ones(dim), "mean": torch.zeros(dim), "std": torch.ones(dim),
         "min": -torch.ones(dim), "max": torch.ones(dim)}
    return {"observation.state": q, "action": {k: v[:4] for k, v in q.items()}}


def _pipeline():
    cfg = PI05SmallConfig(input_features=STATE_10, output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
                          device="cpu")
    return make_pi05_small_pre_post_processors(cfg, dataset_stats=_stats(10))[0]


def _observation(dim: int) -> dict:
    return {"observation.state": torch.zeros(dim), "observation.images.wrist": torch.zeros(3, 32, 32),
            "task": "insert the usb connector into the port"}


def test_a_state_of_another_size_is_refused_naming_both_feature_sets():
    pre = _pipeline()
    assert any(isinstance(s, FeatureCheckProcessorStep) for s in pre.steps)
    with pytest.raises(FeatureMismatchError) as err:
        pre(_observation(7))
    msg = str(err.value)
    assert "observation.state of shape (10,)" in msg and "gives (7,)" in msg
    assert "'observation.images.wrist': (3, 32, 32)" in msg  # the policy's whole feature set
    assert "sim v4" in msg and "retrain" in msg


def test_the_right_schema_passes_unchanged():
    out = _pipeline()(_observation(10))
    assert out["observation.state"].shape[-1] >= 10  # padded to max_state_dim further down, never refused


def test_the_check_survives_a_save_and_reload(tmp_path):
    pre = _pipeline()
    pre.save_pretrained(tmp_path)
    assert FEATURE_CHECK_STEP in (tmp_path / "policy_preprocessor.json").read_text()
    # the tokenizer is rebuilt from code: no artifact folder, so a checkpoint is its flat files
    assert not (tmp_path / "tokenizer").exists() and '"artifacts"' not in (tmp_path / "policy_preprocessor.json").read_text()
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    with pytest.raises(FeatureMismatchError):
        loaded(_observation(7))


def test_the_check_runs_after_renaming_and_once():
    from lerobot.processor import RenameObservationsProcessorStep

    from lerobot_prefflow.policies.feature_check import insert_feature_check

    steps = [RenameObservationsProcessorStep(rename_map={}), "normaliser"]
    check = FeatureCheckProcessorStep(expected={"observation.state": [7]})
    insert_feature_check(steps, check)
    insert_feature_check(steps, FeatureCheckProcessorStep(expected={"observation.state": [7]}))
    assert steps[1] is check and len(steps) == 3
