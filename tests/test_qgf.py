"""The `qgf` baseline: registered with LeRobot, prefflow's network and sampler with an outcome critic's loss, and
the old `objective` field (the critic was `prefflow --policy.objective=outcome`) refused naming `qgf`."""

from __future__ import annotations

import json
import math

import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig, removed_flags_error
from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors
from lerobot_prefflow.policies.qgf.configuration_qgf import QGFConfig
from lerobot_prefflow.policies.qgf.modeling_qgf import QGFPolicy

from .conftest import ACTION_DIM, make_policy, raw_batch


def make_qgf(base_dir) -> QGFPolicy:
    torch.manual_seed(0)  # as conftest.make_policy seeds the scorer
    return QGFPolicy(QGFConfig(base_path=str(base_dir), device="cpu", push_to_hub=False,
                               output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}))


@pytest.fixture(scope="module")
def critic(base_dir):
    return make_qgf(base_dir)


def outcome_batch(policy, labels=(1.0, 0.0, 1.0, 0.0)):
    raw = raw_batch(len(labels), roles=[3.0] * len(labels))
    raw["observation.prefflow.outcome"] = torch.tensor(labels)[:, None]
    pre, _ = make_prefflow_pre_post_processors(policy.config)
    return pre(raw)


def test_qgf_is_registered_with_its_policy_and_processors():
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    from lerobot_prefflow.policies.qgf import processor_qgf

    assert PreTrainedConfig.get_choice_class("qgf") is QGFConfig and QGFConfig().type == "qgf"
    assert get_policy_class("qgf") is QGFPolicy
    assert hasattr(processor_qgf, "make_qgf_pre_post_processors")


def test_the_critic_is_prefflows_network_and_fits_outcomes_by_bce(critic, base_dir):
    prefflow = make_policy(base_dir)  # the same seed: the same initial scorer, tensor for tensor
    for (name, a), (_, b) in zip(critic.scorer.state_dict().items(), prefflow.scorer.state_dict().items(),
                                 strict=True):
        assert torch.equal(a, b), name
    batch = outcome_batch(critic)
    loss, logs = critic.forward(batch)
    tokens, mask = critic.conditioning(batch)
    logits = critic.scorer(critic.scorer.project_context(tokens), mask,
                           batch["observation.prefflow.human_chunk"][:, :10].float())
    expected = torch.nn.functional.binary_cross_entropy_with_logits(logits, torch.tensor([1.0, 0.0, 1.0, 0.0]))
    assert math.isclose(loss.item(), expected.item(), rel_tol=1e-6) and logs["n_outcome"] == 4.0
    loss.backward()
    assert all(p.grad is not None for p in critic.scorer.parameters() if p.requires_grad)
    with pytest.raises(KeyError, match="role 3"):
        critic.forward(make_prefflow_pre_post_processors(critic.config)[0](raw_batch(4)))


def test_an_old_objective_field_loads_as_prefflow_or_names_qgf(base_dir, tmp_path):
    make_policy(base_dir).save_pretrained(tmp_path)
    raw = json.loads((tmp_path / "config.json").read_text())
    for value in ("preference", "outcome"):  # training-only: the saved weights deploy the same either way
        (tmp_path / "config.json").write_text(json.dumps({**raw, "objective": value}))
        cfg = PrefflowConfig.from_pretrained(str(tmp_path))
        assert cfg.type == "prefflow" and not hasattr(cfg, "objective")
    message = removed_flags_error(["--policy.type=prefflow", "--policy.objective=outcome"])
    assert message is not None and "`--policy.objective` is now the `qgf` policy type" in message
    (tmp_path / "config.json").write_text(json.dumps(raw))
    assert "qgf" in removed_flags_error([f"--policy.path={tmp_path}", "--policy.objective=outcome"])
    # LeRobot's own multi_task_dit has an `objective` field: another policy's flag is left to it
    assert removed_flags_error(["--policy.type=multi_task_dit", "--policy.objective=flow_matching"]) is None
    assert removed_flags_error(["--policy.type=prefflow", "--policy.guidance.weight=2"]) is None
