"""The pi0 and SmolVLA backbones: λ = 0 reproduces each base's own sampler bit for bit, SmolVLA's in-place KV
cache crop survives guidance, pi0's state reaches the scorer, and the base check names the supported types."""

from __future__ import annotations

import pytest
import torch

from lerobot_prefflow.base import BaseResolutionError, supported_base_config
from lerobot_prefflow.guidance import Guidance, rerank_chunks, sample_guided_chunk
from lerobot_prefflow.guidance_config import GuidanceConfig

from .conftest import ACTION_DIM, CAMERAS, STATE_DIM, make_policy, raw_batch
from .test_guidance import TargetScorer

B = 3


@pytest.fixture(scope="module")
def smolvla_dir(tmp_path_factory):
    from lerobot_prefflow.policies.smolvla_small.checkpoint import write_smolvla_small_checkpoint

    return write_smolvla_small_checkpoint(tmp_path_factory.mktemp("smolvla") / "smolvla_small", CAMERAS,
                                          STATE_DIM, ACTION_DIM)


@pytest.fixture(scope="module")
def pi0_dir(tmp_path_factory):
    from lerobot_prefflow.policies.pi0_small.configuration_pi0_small import PI0SmallConfig
    from lerobot_prefflow.policies.pi0_small.modeling_pi0_small import PI0SmallPolicy
    from lerobot_prefflow.policies.pi0_small.processor_pi0_small import make_pi0_small_pre_post_processors
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_small_checkpoint

    return write_small_checkpoint(tmp_path_factory.mktemp("pi0") / "pi0_small", PI0SmallConfig, PI0SmallPolicy,
                                  make_pi0_small_pre_post_processors, CAMERAS, STATE_DIM, ACTION_DIM)


def prefflow_and_batch(base_dir, **overrides):
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    policy = make_policy(base_dir, **overrides)
    pre, _ = make_prefflow_pre_post_processors(policy.config)
    return policy, pre(raw_batch(B))


def fixed_noise(seed: int = 3) -> torch.Tensor:
    return torch.randn(B, 50, 32, generator=torch.Generator().manual_seed(seed))


def test_smolvla_lambda_zero_is_bit_identical_to_smolvlas_sampler(smolvla_dir):
    policy, batch = prefflow_and_batch(smolvla_dir, guidance=GuidanceConfig(weight=0.0))
    assert type(policy.backbone).__name__ == "SmolVLABackbone"
    expected = policy.base.predict_action_chunk(dict(batch), noise=fixed_noise())
    assert torch.equal(policy.predict_action_chunk(batch, noise=fixed_noise()), expected)
    assert expected.shape == (B, 50, ACTION_DIM)


def test_guidance_leaves_smolvlas_kv_cache_intact(smolvla_dir):
    """SmolVLA crops its KV cache in place after each step: guided samples from one encoding must agree with
    each other and with a fresh encoding, and the cache must keep exactly its prefix."""
    policy, batch = prefflow_and_batch(smolvla_dir)
    backbone = policy.backbone
    encoded = backbone.encode(batch)
    pad_masks, cache = encoded.sampler_state
    before = [(k.clone(), v.clone()) for k, v, _ in cache]
    scorer, guidance = TargetScorer(torch.full((1, 10, ACTION_DIM), 0.5)), Guidance(5.0, 10)
    first = sample_guided_chunk(backbone, encoded, scorer, guidance, noise=fixed_noise())
    second = sample_guided_chunk(backbone, encoded, scorer, guidance, noise=fixed_noise())
    with torch.inference_mode():  # as lerobot-eval samples; ∇ through the velocity still works
        through = sample_guided_chunk(backbone, backbone.encode(batch), scorer,
                                      Guidance(5.0, 10, through_velocity=True), noise=fixed_noise())
    rerank_chunks(backbone, encoded, scorer, 2, 10, noise=torch.randn(2 * B, 50, 32))
    fresh = sample_guided_chunk(backbone, backbone.encode(batch), scorer, guidance, noise=fixed_noise())
    assert torch.equal(first, second) and torch.equal(first, fresh)
    assert torch.isfinite(through).all()
    for (k0, v0), (k1, v1, _) in zip(before, cache, strict=True):
        assert k1.shape[-2] == pad_masks.shape[1] and torch.equal(k0, k1) and torch.equal(v0, v1)
    plain = sample_guided_chunk(backbone, encoded, scorer, Guidance(0.0, 10), noise=fixed_noise())
    assert (first[:, :10, :ACTION_DIM] - 0.5).square().mean() < (plain[:, :10, :ACTION_DIM] - 0.5).square().mean()


def test_pi0_lambda_zero_is_bit_identical_to_pi0s_sampler(pi0_dir):
    policy, batch = prefflow_and_batch(pi0_dir, guidance=GuidanceConfig(weight=0.0))
    base = policy.base
    assert type(policy.backbone).__name__ == "PI0Backbone"
    images, img_masks = base._preprocess_images(batch)
    with torch.no_grad():
        expected = base.model.sample_actions(images, img_masks, batch["observation.language.tokens"],
                                             batch["observation.language.attention_mask"],
                                             base.prepare_state(batch), noise=fixed_noise())
    assert torch.equal(policy.predict_action_chunk(batch, noise=fixed_noise()), expected[:, :, :ACTION_DIM])


def test_pi0_gives_the_scorer_the_state(pi0_dir):
    """pi0's prefix has no state; the backbone appends it as one more conditioning token."""
    policy, batch = prefflow_and_batch(pi0_dir)
    encoded = policy.backbone.encode(batch)
    state = policy.base.prepare_state(batch)
    assert encoded.tokens.shape[1] == encoded.sampler_state[0].shape[1] + 1 and encoded.mask[:, -1].all()
    assert torch.equal(encoded.tokens[:, -1, : state.shape[1]], state.float())
    assert not encoded.tokens[:, -1, state.shape[1]:].any()
    other = dict(batch, **{"observation.state": batch["observation.state"] + 0.5})
    with torch.no_grad():
        scores = [policy.scorer(policy.scorer.project_context(policy.backbone.encode(b).tokens), encoded.mask,
                                batch["observation.prefflow.human_chunk"][:, :10]) for b in (batch, other)]
    assert not torch.allclose(*scores)


def test_base_check_accepts_each_family_and_names_them_when_refusing():
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    for config in (PI05Config(), PI0Config(), SmolVLAConfig(),
                   *(PreTrainedConfig.get_choice_class(t)() for t in ("pi05_small", "pi0_small", "smolvla_small"))):
        assert supported_base_config(config) is config
    with pytest.raises(BaseResolutionError, match="pi05, pi05_small, pi0, pi0_small, smolvla, smolvla_small"):
        supported_base_config(ACTConfig())
    with pytest.raises(BaseResolutionError, match="adapt_to_pi_aloha"):
        supported_base_config(SmolVLAConfig(adapt_to_pi_aloha=True))
    with pytest.raises(BaseResolutionError, match="use_cache"):
        supported_base_config(SmolVLAConfig(use_cache=False))


@pytest.mark.parametrize("fixture", ["base_dir", "pi0_dir", "smolvla_dir"])
def test_prefix_both_is_the_embeddings_then_the_hidden_states(fixture, request):
    """`feature_source=prefix_both`: one sequence of every prefix token's input embedding, then its hidden state,
    with the mask repeated (pi0 keeps its state token at the end)."""
    base_dir = request.getfixturevalue(fixture)
    seen = {}
    for source in ("prefix_embeddings", "prefix_hidden_states", "prefix_both"):
        policy, batch = prefflow_and_batch(base_dir, feature_source=source)
        with torch.no_grad():
            seen[source] = policy.backbone.encode(batch)
    emb, hid, both = seen["prefix_embeddings"], seen["prefix_hidden_states"], seen["prefix_both"]
    extra = 1 if fixture == "pi0_dir" else 0  # pi0's state token
    n = emb.tokens.shape[1] - extra
    assert both.tokens.shape[1] == 2 * n + extra and both.tokens.dtype == torch.float32
    torch.testing.assert_close(both.tokens[:, :n], emb.tokens[:, :n])
    torch.testing.assert_close(both.tokens[:, n:2 * n], hid.tokens[:, :n])
    torch.testing.assert_close(both.mask[:, :n], both.mask[:, n:2 * n])
