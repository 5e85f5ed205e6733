"""The `flowdagger` baseline (FlowDAgger on a frozen base): registered with LeRobot, the base frozen and never
saved, the BC objective on the pairs dataset with its inversion cache, deployment at α = 1 (the base sampled from
steer(s), deterministic) and α = 0 (the base itself, bit for bit), a steering-only checkpoint, and lerobot-train."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors import safe_open

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig

from lerobot_prefflow.policies.flowdagger.configuration_flowdagger import FlowDAggerConfig
from lerobot_prefflow.policies.flowdagger.modeling_flowdagger import (
    FlowDAggerPolicy,
    select_rows,
    steered_noise,
    target_chunks,
)
from lerobot_prefflow.policies.flowdagger.processor_flowdagger import make_flowdagger_pre_post_processors

from .conftest import ACTION_DIM, raw_batch
from .test_end_to_end import BIN, TRAIN_FLAGS, run

# Two flow steps keep the inversion (2 + 2·(1 + fp_iters) + 2 velocity calls per pair) cheap where only the
# objective's plumbing is tested; deployment tests use the base's own 10 steps.
FAST = {"num_inference_steps": 2}


def make_flowdagger(base_dir, **overrides) -> FlowDAggerPolicy:
    torch.manual_seed(0)
    config = FlowDAggerConfig(base_path=str(base_dir), device="cpu", push_to_hub=False,
                              output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
                              **overrides)
    return FlowDAggerPolicy(config)


@pytest.fixture(scope="module")
def policy(base_dir):
    return make_flowdagger(base_dir)


@pytest.fixture(scope="module")
def batch(policy):
    pre, _ = make_flowdagger_pre_post_processors(policy.config)
    return pre(raw_batch(4))


def fixed_eps(seed: int = 3) -> torch.Tensor:
    return torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(seed))


def test_config_is_registered_and_checked():
    from lerobot.policies.factory import get_policy_class

    assert PreTrainedConfig.get_choice_class("flowdagger") is FlowDAggerConfig
    assert get_policy_class("flowdagger") is FlowDAggerPolicy
    with pytest.raises(ValueError, match="steer_weight"):
        FlowDAggerConfig(base_path="x", steer_weight=1.5)
    with pytest.raises(ValueError, match="base_path"):
        FlowDAggerConfig().validate_features()


def test_closed_forms():
    steer, eps = torch.randn(2, 3, 4), torch.randn(2, 3, 4)
    assert steered_noise(steer, eps, 1.0) is steer and steered_noise(steer, eps, 0.0) is eps
    torch.testing.assert_close(steered_noise(steer, eps, 0.6), 0.6 * steer + 0.8 * eps)
    base_chunk, human = torch.zeros(2, 6, 5), torch.ones(2, 2, 3)
    target = target_chunks(base_chunk, human, offset=1)
    assert target[:, 1:3, :3].eq(1).all() and target.sum() == human.sum()
    rows = select_rows({"a": torch.arange(4), "task": list("wxyz"), "n": 7}, torch.tensor([1, 3]), 4)
    assert rows["a"].tolist() == [1, 3] and rows["task"] == ["x", "z"] and rows["n"] == 7


def test_the_base_is_frozen_and_never_optimised_or_saved(policy):
    base_params = list(policy.base.parameters())
    assert base_params and not any(p.requires_grad for p in base_params)
    optimised = {id(p) for p in policy.get_optim_params()}
    assert optimised == {id(p) for p in policy.steering.parameters()}
    assert optimised.isdisjoint(id(p) for p in base_params)
    assert all(key.startswith("steering.") for key in policy.state_dict())
    policy.train()
    assert not policy.base.training  # lerobot-train's policy.train() never reaches the base
    policy.eval()


def test_forward_inverts_each_pair_once_and_regresses_the_steering_net(base_dir, batch):
    policy = make_flowdagger(base_dir, **FAST)
    loss, logs = policy.forward(batch)
    assert torch.isfinite(loss) and loss.item() == pytest.approx(logs["loss"])
    assert logs["n_pairs"] == 2 and logs["n_inverted"] == 2  # raw_batch: rows 0 and 2 are pairs, 1 and 3 anchors
    assert 0.0 <= logs["kept_fraction"] <= 1.0
    # the tiny base's velocity is smooth: the inversion re-samples the human window far below the threshold
    assert logs["kept_fraction"] == 1.0 and logs["inversion_mse"] < 1e-6
    loss.backward()
    assert all(p.grad is not None for p in policy.steering.parameters())
    assert not any(p.grad is not None for p in policy.base.parameters())

    again, logs_again = policy.forward(batch)  # cached: no inversion, the same targets
    assert logs_again["n_inverted"] == 0 and logs_again["n_cached"] == 2
    assert again.item() == pytest.approx(loss.item())

    # a batch mixing a cached pair (index 0) and a new one (index 10): only the new one is inverted, on a
    # prefix pass of its own row, and matches what inverting it in a full batch gives
    mixed = dict(batch, index=torch.tensor([0, 1, 10, 11]))
    _, logs_mixed = policy.forward(mixed)
    assert logs_mixed["n_inverted"] == 1 and logs_mixed["n_cached"] == 3
    with torch.no_grad():
        in_full_batch, _ = policy.invert_pairs(policy.backbone.encode(mixed),
                                               mixed["observation.prefflow.human_chunk"][:, :10].float(),
                                               mixed["index"].tolist())
    torch.testing.assert_close(policy._inverted[10][0], in_full_batch[2], atol=1e-5, rtol=0)

    policy.config.inversion_mse_threshold = 1e-30  # every pair dropped: a zero loss that still backpropagates
    dropped, logs_dropped = policy.forward(batch)
    assert logs_dropped["kept_fraction"] == 0.0 and dropped.item() == 0.0
    dropped.backward()


def test_alpha_one_is_deterministic_and_is_the_base_sampled_from_steer(policy, batch):
    policy.config.steer_weight = 1.0
    first, second = policy.predict_action_chunk(batch), policy.predict_action_chunk(batch)
    assert torch.equal(first, second)
    with torch.no_grad():
        steer = policy.steer(policy.backbone.encode(batch))
    assert torch.equal(first, policy.base.predict_action_chunk(dict(batch), noise=steer.clone()))
    assert first.shape == (4, 50, ACTION_DIM)


@pytest.mark.parametrize("alpha", [0.0, 0.6])
def test_other_alphas_mix_steer_and_the_bases_noise(policy, batch, alpha):
    policy.config.steer_weight = alpha
    try:
        got = policy.predict_action_chunk(batch, noise=fixed_eps())
    finally:
        policy.config.steer_weight = 1.0
    with torch.no_grad():
        steer = policy.steer(policy.backbone.encode(batch))
    noise = fixed_eps() if alpha == 0.0 else alpha * steer + math.sqrt(1 - alpha**2) * fixed_eps()
    expected = policy.base.predict_action_chunk(dict(batch), noise=noise)
    assert torch.equal(got, expected)  # α = 0: the frozen base's own sampler, bit for bit


def test_select_action_executes_n_action_steps_then_replans(policy, batch):
    policy.reset()
    chunk = policy.predict_action_chunk(batch)
    actions = [policy.select_action(batch) for _ in range(policy.config.n_action_steps)]
    assert torch.equal(torch.stack(actions, 1), chunk[:, : policy.config.n_action_steps])
    assert len(policy._action_queue) == 0


def test_save_and_load_keep_only_the_steering_weights_and_reproduce_actions(policy, batch, tmp_path):
    with torch.no_grad():  # move away from the seeded init, so that loading is what reproduces the actions
        for p in policy.steering.parameters():
            p.add_(0.01 * torch.randn_like(p))
    policy.save_pretrained(tmp_path)
    with safe_open(str(tmp_path / "model.safetensors"), "pt") as fh:
        keys = list(fh.keys())
    assert keys and all(k.startswith("steering.") for k in keys)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["type"] == "flowdagger" and saved["base_fingerprint"] == policy.config.base_fingerprint
    torch.manual_seed(123)
    reloaded = FlowDAggerPolicy.from_pretrained(tmp_path)
    assert torch.equal(reloaded.predict_action_chunk(batch), policy.predict_action_chunk(batch))


@pytest.mark.slow
def test_lerobot_train_trains_flowdagger_on_pairs(base_dir, pairs_dir, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    run([str(BIN / "lerobot-train"), "--policy.type=flowdagger", f"--policy.base_path={base_dir}",
         "--policy.num_inference_steps=2", "--dataset.repo_id=local/pairs", f"--dataset.root={pairs_dir}",
         f"--output_dir={tmp_path / 'out'}", "--steps=2", "--save_freq=2", "--batch_size=4", *TRAIN_FLAGS],
        cwd=tmp_path)
    ckpt = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    with safe_open(str(ckpt / "model.safetensors"), "pt") as fh:
        assert all(k.startswith("steering.") for k in fh.keys())
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "flowdagger" and not any(k.startswith("observation.prefflow.")
                                                      for k in config["input_features"])
    # what lerobot-eval does with --policy.path: the policy and the saved processors from the checkpoint
    policy = FlowDAggerPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    with torch.inference_mode():
        action = post(policy.select_action(pre(raw_batch(2))))
    assert action.shape == (2, ACTION_DIM) and torch.isfinite(action).all()


def test_the_sim_adapter_draws_the_noise_the_policy_samples_from(policy):
    """Batched sim evaluation draws each episode's ε itself: for FlowDAgger it must have the base's padded shape
    (the config has no chunk_size of its own), as the base's own `sample_noise` gives."""
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter

    adapter = LeRobotPolicyAdapter.__new__(LeRobotPolicyAdapter)  # only the policy matters for the noise's shape
    adapter.policy = policy
    assert adapter.noise_shape() == tuple(policy.backbone.sample_noise(1, torch.device("cpu")).shape) == (1, 50, 32)
