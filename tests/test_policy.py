"""The `prefflow` policy: frozen base, scorer-only checkpoints, base checks, bad input."""

import importlib.metadata
import json
import shutil

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from lerobot_prefflow.base import BaseResolutionError
from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

from .conftest import ACTION_DIM, make_policy, raw_batch


def test_installed_distribution_name_is_discoverable():
    # LeRobot imports distributions whose *metadata name* starts with lerobot_policy_, verbatim, as a module.
    name = importlib.metadata.distribution("lerobot_policy_prefflow").metadata["Name"]
    assert name == "lerobot_policy_prefflow"
    assert "prefflow" in PreTrainedConfig.get_known_choices()
    assert "pi05_small" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("prefflow") is PrefflowPolicy


def test_only_the_scorer_trains_and_the_base_stays_frozen(base_dir, processors):
    policy = make_policy(base_dir)
    pre, _ = processors
    base_before = {k: v.clone() for k, v in policy.base.state_dict().items()}
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    assert trainable == sum(p.numel() for p in policy.scorer.parameters())
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    losses = []
    for step in range(25):
        policy.train()
        assert not policy.base.training
        loss, logs = policy(pre(raw_batch(8, seed=step % 3)))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(logs["loss_pref"])
    assert all(torch.equal(v, policy.base.state_dict()[k]) for k, v in base_before.items())
    assert not any(p.grad is not None for p in policy.base.parameters())
    # human = robot + 0.5 in every pair: the scorer must learn to rank them.
    assert losses[-1] < losses[0] < 0.75
    assert logs["pair_accuracy"] == 1.0
    assert {"loss", "loss_pref", "loss_cap", "loss_zero", "grad_norm_pairs", "grad_norm_anchors_noisy"} <= logs.keys()


def test_forward_reports_counts_and_skips_empty_terms(policy, processors):
    pre, _ = processors
    loss, logs = policy(pre(raw_batch(4, roles=[2.0, 2.0, 2.0, 2.0])))
    assert logs["n_pairs"] == 0 and logs["n_anchors"] == 4
    assert logs["loss_pref"] == 0.0 and logs["loss"] == pytest.approx(policy.config.lambda_zero * logs["loss_zero"])
    loss.backward()


def test_checkpoint_holds_only_the_scorer_and_reloads(policy, base_dir, tmp_path, processors, batch):
    pre, post = processors
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    with safe_open(str(tmp_path / "model.safetensors"), "pt") as fh:
        keys = list(fh.keys())
    assert keys and all(k.startswith("scorer.") for k in keys)
    size_ratio = (tmp_path / "model.safetensors").stat().st_size / (base_dir / "model.safetensors").stat().st_size
    assert size_ratio < 0.6  # a real pi05 base is 10⁴× larger than the scorer; here the base is tiny too
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["type"] == "prefflow" and config["base_path"] == str(base_dir)
    assert config["base_fingerprint"].startswith("sha256:")

    reloaded = PrefflowPolicy.from_pretrained(tmp_path)
    for k, v in policy.scorer.state_dict().items():
        assert torch.equal(v, reloaded.scorer.state_dict()[k])
    pre2, post2 = make_pre_post_processors(reloaded.config, pretrained_path=str(tmp_path))
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(0))
    raw = raw_batch()
    a = policy.predict_action_chunk(pre(raw), noise=noise.clone())
    b = reloaded.predict_action_chunk(pre2(raw), noise=noise.clone())
    assert torch.equal(a, b)
    actions = post2(b[:, 0])
    assert actions.shape == (4, ACTION_DIM)


def test_wrong_base_is_refused(policy, other_base_dir, tmp_path):
    policy.save_pretrained(tmp_path)
    with pytest.raises(BaseResolutionError, match="trained on a base with weights"):
        _load_with_base(tmp_path, other_base_dir)
    # explicitly allowed: loads, with a warning
    loaded = _load_with_base(tmp_path, other_base_dir, allow_base_mismatch=True)
    assert loaded.config.base_path == str(other_base_dir)


def _load_with_base(checkpoint, base, **overrides):
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.base_path = str(base)
    for k, v in overrides.items():
        setattr(config, k, v)
    return PrefflowPolicy.from_pretrained(checkpoint, config=config)


def test_randomly_initialised_base_is_refused(base_dir, tmp_path):
    broken = tmp_path / "broken_base"
    shutil.copytree(base_dir, broken)
    # Weights under names pi05 does not know: its from_pretrained prints a warning and returns a random model.
    save_file({"unrelated.weight": torch.zeros(3)}, str(broken / "model.safetensors"))
    with pytest.raises(BaseResolutionError, match="random"):
        make_policy(broken)


def test_missing_base_and_non_flow_base_are_refused(tmp_path):
    from lerobot.policies.act.configuration_act import ACTConfig

    with pytest.raises(ValueError, match="base_path"):
        make_policy(None)
    with pytest.raises(BaseResolutionError, match="config.json"):
        make_policy(tmp_path)
    act_dir = tmp_path / "act"
    act_dir.mkdir()
    ACTConfig()._save_pretrained(act_dir)
    save_file({"x": torch.zeros(1)}, str(act_dir / "model.safetensors"))
    with pytest.raises(BaseResolutionError, match="pi05, pi05_small, pi0"):
        make_policy(act_dir)


def test_shape_mismatches_are_refused(base_dir):
    from lerobot.configs import FeatureType, PolicyFeature

    with pytest.raises(ValueError, match="larger than the base's chunk"):
        make_policy(base_dir, scored_steps=51)
    with pytest.raises(ValueError, match="dims but the base acts in"):
        from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

        PrefflowPolicy(PrefflowConfig(base_path=str(base_dir), device="cpu",
                                      output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))}))


def test_dataset_without_pair_columns_is_refused(base_dir):
    class Meta:
        features = {"observation.state": {"shape": (10,)}, "action": {"shape": (4,)}}

    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

    with pytest.raises(ValueError, match="not a prefflow pairs dataset"):
        PrefflowPolicy(PrefflowConfig(base_path=str(base_dir), device="cpu"), dataset_meta=Meta())


def test_config_validates_its_knobs():
    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

    for bad, match in [({"inference_mode": "beam"}, "inference_mode"), ({"scored_steps": 0}, "scored_steps"),
                       ({"num_inference_steps": 0}, "num_inference_steps"),
                       ({"scorer_width": 30, "scorer_heads": 4}, "divisible"),
                       ({"feature_source": "pixels"}, "feature_source")]:
        with pytest.raises(ValueError, match=match):
            PrefflowConfig(**bad)
    config = PrefflowConfig()
    assert (config.scored_steps, config.n_action_steps, config.inference_mode) == (10, 10, "guided")


@pytest.mark.parametrize("source", ["prefix_embeddings", "prefix_hidden_states"])
def test_both_feature_sources(base_dir, processors, source):
    policy = make_policy(base_dir, feature_source=source)
    pre, _ = processors
    encoded = policy.backbone.encode(pre(raw_batch(2)))
    assert encoded.tokens.shape[:2] == encoded.mask.shape and encoded.tokens.dtype == torch.float32
    loss, _ = policy(pre(raw_batch(2)))
    assert torch.isfinite(loss)


def test_the_cross_state_term_scores_another_episodes_human_chunk_at_each_state(base_dir, processors):
    """lambda_cross_state > 0 (an extension of the paper's objective): a logged, differentiable extra term."""
    pre, _ = processors
    policy = make_policy(base_dir, lambda_cross_state=0.5)
    raw = raw_batch(6, roles=[1.0] * 6)
    with pytest.raises(KeyError, match="episode_index"):
        policy(pre(raw))
    raw["episode_index"] = torch.tensor([0, 0, 1, 1, 2, 2])  # one pairs-dataset episode per takeover episode
    loss, logs = policy(pre(raw))
    assert logs["loss_cross"] > 0
    expected = logs["loss_pref"] + policy.config.lambda_cap * logs["loss_cap"] + 0.5 * logs["loss_cross"]
    assert logs["loss"] == pytest.approx(expected, rel=1e-5)
    loss.backward()
    assert all(p.grad is not None for p in policy.scorer.parameters() if p.requires_grad)
    plain = make_policy(base_dir)
    assert "loss_cross" not in plain(pre(raw))[1]
