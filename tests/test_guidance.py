"""Guided sampling: exact base reproduction at λ = 0, the direction of guidance, and its edge cases."""

import shutil

import pytest
import torch
from torch import nn

from lerobot_prefflow.backbones.pi05 import PI05Backbone
from lerobot_prefflow.guidance import (
    Guidance,
    GuidanceStats,
    make_guided_denoise_fn,
    preference_gradient,
    sample_guided_chunk,
)
from lerobot_prefflow.guidance_config import GuidanceConfig


class TargetScorer(nn.Module):
    """F(s, a) = −‖a − target‖² / K: its optimum is known, so guidance must pull â0 towards `target`.
    (A `lerobot_prefflow.scoring.Scorer`.)"""

    def __init__(self, target: torch.Tensor, scale: float = 1.0):
        super().__init__()
        self.target = target
        self.scale = scale
        self.scored_steps, self.action_dim = target.shape[1:]

    def project_context(self, tokens):
        return tokens

    def precompute_keys_values(self, context):
        return None

    def forward(self, context, mask, actions, keys_values=None):
        return -self.scale * (actions - self.target).square().sum((1, 2)) / actions.shape[1]


class NaNScorer(TargetScorer):
    def forward(self, context, mask, actions, keys_values=None):
        out = super().forward(context, mask, actions)
        return out * torch.tensor([float("nan")] + [1.0] * (out.shape[0] - 1))


def test_lambda_zero_is_bit_identical_to_pi05(policy, batch):
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(3))
    expected = policy.base.predict_action_chunk(batch, noise=noise.clone())
    policy.config.guidance.weight = 0.0
    try:
        got = policy.predict_action_chunk(batch, noise=noise.clone())
    finally:
        policy.config.guidance.weight = 1.0
    assert torch.equal(got, expected)


def test_guidance_moves_samples_towards_the_scorer_optimum(policy, batch):
    backbone = PI05Backbone(policy.base)
    encoded = backbone.encode(batch)
    target = torch.full((1, 10, 4), 0.7)
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(0))
    plain = sample_guided_chunk(backbone, encoded, TargetScorer(target), Guidance(0.0, 10), noise=noise.clone())
    guided = sample_guided_chunk(backbone, encoded, TargetScorer(target), Guidance(20.0, 10), noise=noise.clone())
    err_plain = (plain[:, :10, :4] - target).square().mean()
    err_guided = (guided[:, :10, :4] - target).square().mean()
    assert err_guided < 0.5 * err_plain


def test_only_first_k_steps_and_real_dims_are_guided(policy, batch):
    backbone = PI05Backbone(policy.base)
    encoded = backbone.encode(batch)
    x_t = torch.randn(4, 50, 32)
    t = torch.full((4,), 0.6)  # flow step 4 of 10
    base_v = backbone.velocity(encoded, x_t, t)
    guided_fn = make_guided_denoise_fn(backbone, encoded, TargetScorer(torch.ones(1, 10, 4)), Guidance(1.0, 10), 10)
    delta = guided_fn(x_t, t, 4) - base_v
    assert delta[:, :10, :4].abs().min() > 0
    assert torch.equal(delta[:, 10:], torch.zeros_like(delta[:, 10:]))
    assert torch.equal(delta[:, :, 4:], torch.zeros_like(delta[:, :, 4:]))
    # v' = v − λ∇F(â0) with â0 = x_t − t·v and ∇F = −2(â0 − target)/K
    clean = x_t - 0.6 * base_v
    expected = base_v[:, :10, :4] - 1.0 * (-2.0 * (clean[:, :10, :4] - 1.0) / 10)
    assert torch.allclose(guided_fn(x_t, t, 4)[:, :10, :4], expected, atol=1e-5)


def test_guidance_works_inside_inference_mode(policy, batch):
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(5))
    outside = policy.predict_action_chunk(batch, noise=noise.clone())
    with torch.inference_mode():
        inside = policy.predict_action_chunk(batch, noise=noise.clone())
    assert torch.allclose(inside, outside, atol=1e-6)
    assert len(policy.last_guidance_stats.grad_norms) == policy.backbone.num_inference_steps


def test_non_finite_gradient_leaves_the_step_unguided_and_is_counted(policy, batch):
    backbone = PI05Backbone(policy.base)
    encoded = backbone.encode(batch)
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(0))
    stats = GuidanceStats()
    target = torch.full((1, 10, 4), 0.7)
    out = sample_guided_chunk(backbone, encoded, NaNScorer(target), Guidance(0.5, 10), noise=noise.clone(), stats=stats)
    plain = sample_guided_chunk(backbone, encoded, TargetScorer(target), Guidance(0.0, 10), noise=noise.clone())
    guided = sample_guided_chunk(backbone, encoded, TargetScorer(target), Guidance(0.5, 10), noise=noise.clone())
    assert torch.isfinite(out).all()
    assert stats.non_finite_steps == backbone.num_inference_steps  # sample 0 at every step
    assert torch.allclose(out[0], plain[0], atol=1e-6)  # sample 0 left unguided
    assert torch.allclose(out[1:], guided[1:], atol=1e-6)  # the others guided as usual


def test_guidance_norm_cap(policy, batch):
    backbone = PI05Backbone(policy.base)
    encoded = backbone.encode(batch)
    x_t, t = torch.randn(4, 50, 32), torch.full((4,), 0.5)
    stats = GuidanceStats()
    fn = make_guided_denoise_fn(backbone, encoded, TargetScorer(torch.ones(1, 10, 4), 100.0),
                                Guidance(1.0, 10, max_norm=0.1), 10, stats=stats)
    delta = fn(x_t, t, 5) - backbone.velocity(encoded, x_t, t)
    assert delta.flatten(1).norm(dim=1).max().item() == pytest.approx(0.1, rel=1e-4)
    assert stats.clipped_steps == 4


def test_preference_gradient_from_inference_tensors():
    scorer = TargetScorer(torch.zeros(1, 2, 1))
    with torch.inference_mode():
        actions = torch.ones(1, 2, 1)
        grads = preference_gradient(scorer, torch.zeros(1, 1, 1), torch.ones(1, 1, dtype=torch.bool), actions)
    assert grads.flatten().tolist() == pytest.approx([-1.0, -1.0])  # −2(a − 0)/K with K = 2


def test_prefix_is_encoded_once_per_chunk(policy, batch):
    before = policy.backbone.prefix_encodes
    policy.predict_action_chunk(batch)
    assert policy.backbone.prefix_encodes - before == 1
    policy.config.inference_mode = "rerank"
    try:
        chunk = policy.predict_action_chunk(batch)
    finally:
        policy.config.inference_mode = "guided"
    assert policy.backbone.prefix_encodes - before == 2
    assert chunk.shape == (4, 50, 4)


def test_rerank_returns_the_best_candidate(policy, batch):
    from lerobot_prefflow.guidance import rerank_chunks

    backbone = policy.backbone
    encoded = backbone.encode(batch)
    target = torch.full((1, 10, 4), 0.7)
    noise = torch.randn(4 * 5, 50, 32, generator=torch.Generator().manual_seed(2))
    chunks, scores = rerank_chunks(backbone, encoded, TargetScorer(target), 5, 10, noise=noise)
    assert scores.shape == (4, 5)
    best_scores = TargetScorer(target)(None, None, chunks[:, :10, :4])
    assert torch.allclose(best_scores, scores.max(dim=1).values, atol=1e-5)


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None, reason="needs a C++ compiler")
def test_compiled_guidance_matches_eager_autograd(policy, batch):
    """`guidance.compile=True` gives the same guided chunk as eager autograd (to float precision)."""
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():  # as lerobot-eval calls it
        eager = policy.predict_action_chunk(batch, noise=noise.clone())
        policy.config.guidance.compile = True
        try:
            compiled = policy.predict_action_chunk(batch, noise=noise.clone())
            again = policy.predict_action_chunk(batch, noise=noise.clone())
        finally:
            policy.config.guidance.compile = False
    assert policy._compiled_step is not None
    assert not torch.equal(eager, policy.base.predict_action_chunk(batch, noise=noise.clone()))  # guidance acted
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-5)
    assert torch.equal(compiled, again)


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None, reason="needs a C++ compiler")
def test_compiled_guidance_step_matches_eager_with_a_cap_and_a_new_weight_without_recompiling(policy, batch):
    """λ and the norm cap are tensor inputs of the compiled graph: changing them reuses it and stays exact."""
    from torch._dynamo.utils import counters

    from lerobot_prefflow.guidance import CompiledGuidance, guide_velocity, preference_gradient

    backbone, scorer = policy.backbone, policy.scorer
    encoded = backbone.encode(batch)
    with torch.no_grad():
        context = scorer.project_context(encoded.tokens)
        keys_values = scorer.precompute_keys_values(context)
    x_t, t = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(1)), torch.full((4,), 0.7)
    v = backbone.velocity(encoded, x_t, t)
    compiled = CompiledGuidance(scorer)
    before = counters["stats"]["unique_graphs"]
    compiled(x_t, t, v, 10, 4, 1.0, None, context, encoded.mask, keys_values)
    graphs = counters["stats"]["unique_graphs"]
    assert graphs == before + 1  # compiled once for this shape
    uncapped = compiled(x_t, t, v, 10, 4, 3.0, None, context, encoded.mask, keys_values)[0]
    half_smallest_step = 0.5 * (uncapped - v)[:, :10, :4].flatten(1).norm(dim=1).min().item()
    for weight, cap in [(0.5, None), (3.0, half_smallest_step)]:
        got = compiled(x_t, t, v, 10, 4, weight, cap, context, encoded.mask, keys_values)
        want = guide_velocity(lambda clean: preference_gradient(scorer, context, encoded.mask, clean, keys_values),
                              x_t, t, v, 10, 4, weight, cap)
        for g, w in zip(got, want, strict=True):
            torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-6)
    assert bool(got[3].all())  # the cap clipped every sample
    assert counters["stats"]["unique_graphs"] == graphs


def test_guidance_dims_leave_the_other_dims_to_the_base(policy, batch):
    backbone = PI05Backbone(policy.base)
    encoded = backbone.encode(batch)
    x_t, t = torch.randn(4, 50, 32), torch.full((4,), 0.6)
    base_v = backbone.velocity(encoded, x_t, t)
    scorer = TargetScorer(torch.ones(1, 10, 4))
    all_dims = make_guided_denoise_fn(backbone, encoded, scorer, Guidance(1.0, 10), 10)(x_t, t, 4)
    some = make_guided_denoise_fn(backbone, encoded, scorer, Guidance(1.0, 10, dims=(0, 3)), 10)(x_t, t, 4)
    assert torch.equal(some[:, :, [1, 2]], base_v[:, :, [1, 2]])
    assert torch.allclose(some[:, :, [0, 3]], all_dims[:, :, [0, 3]], atol=1e-6)


def test_guidance_dims_are_checked_against_the_config_and_the_base(base_dir):
    from .conftest import make_policy

    for bad in ([], [1, 1], [-1]):
        with pytest.raises(ValueError, match=r"`guidance\.dims`"):
            GuidanceConfig(dims=bad)
    with pytest.raises(ValueError, match=r"actions have 4 dims \(0 … 3\)"):
        make_policy(base_dir, guidance=GuidanceConfig(dims=[0, 4]))


def test_guidance_stats_of_every_chunk_are_recorded_on_request(policy, batch):
    assert policy.predict_action_chunk(batch) is not None and policy._guidance_log is None  # off by default
    log = policy.record_guidance_stats()
    policy.predict_action_chunk(batch)
    policy.predict_action_chunk(batch)
    policy.config.inference_mode = "base"
    try:
        policy.predict_action_chunk(batch)  # unguided: nothing to record
    finally:
        policy.config.inference_mode = "guided"
    assert len(log) == 2
    assert all(len(s.grad_norms) == policy.backbone.num_inference_steps and s.grad_norms[0].shape == (4,)
               for s in log)
