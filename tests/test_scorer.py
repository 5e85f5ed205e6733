"""The scorer's architecture: per-step independence, no action residual, gradients through both."""

import torch

from lerobot_prefflow.scorer import PreferenceScorer
from lerobot_prefflow.scoring import score_and_gradient


def make(temporal: bool = False) -> PreferenceScorer:
    torch.manual_seed(0)
    return PreferenceScorer(conditioning_dim=16, action_dim=4, scored_steps=10, width=32, num_heads=4,
                            temporal_self_attention=temporal).eval()


def inputs():
    g = torch.Generator().manual_seed(1)
    tokens = torch.randn(3, 12, 16, generator=g)
    mask = torch.ones(3, 12, dtype=torch.bool)
    mask[0, 8:] = False
    actions = torch.randn(3, 10, 4, generator=g)
    return tokens, mask, actions


def test_changing_step_j_changes_only_f_j():
    scorer = make()
    tokens, mask, actions = inputs()
    context = scorer.project_context(tokens)
    before = scorer.step_scores(context, mask, actions)
    moved = actions.clone()
    moved[:, 3] += 1.0
    after = scorer.step_scores(context, mask, moved)
    changed = (after - before).abs() > 1e-6
    assert changed[:, 3].all()
    assert not changed[:, [0, 1, 2, 4, 5, 6, 7, 8, 9]].any()
    assert torch.allclose(scorer(context, mask, actions), before.mean(-1))


def test_temporal_self_attention_couples_steps():
    scorer = make(temporal=True)
    tokens, mask, actions = inputs()
    context = scorer.project_context(tokens)
    moved = actions.clone()
    moved[:, 3] += 1.0
    diff = (scorer.step_scores(context, mask, moved) - scorer.step_scores(context, mask, actions)).abs()
    assert (diff[:, [0, 9]] > 1e-6).all()


def test_no_action_residual_so_uniform_context_gives_zero_gradient():
    # With identical context tokens the attention output is the same whatever the query, so F cannot depend on a.
    scorer = make()
    tokens = torch.randn(1, 1, 16).expand(2, 12, 16).contiguous()
    mask = torch.ones(2, 12, dtype=torch.bool)
    context = scorer.project_context(tokens)
    _, grads = score_and_gradient(scorer, context, mask, torch.randn(2, 10, 4), create_graph=False)
    assert grads.abs().max().item() < 1e-6


def test_masked_tokens_are_ignored():
    scorer = make()
    tokens, mask, actions = inputs()
    context = scorer.project_context(tokens)
    garbage = context.clone()
    garbage[0, 8:] = 1e3  # masked positions of sample 0
    assert torch.allclose(scorer(context, mask, actions), scorer(garbage, mask, actions))


def test_gradient_is_per_sample_and_differentiable():
    scorer = make()
    tokens, mask, actions = inputs()
    context = scorer.project_context(tokens)
    _, grads = score_and_gradient(scorer, context, mask, actions, create_graph=True)
    _, single = score_and_gradient(scorer, context[1:2], mask[1:2], actions[1:2], create_graph=False)
    assert torch.allclose(grads[1:2], single, atol=1e-6)
    grads.square().sum().backward()  # double backward works (no fused attention kernels)
    assert scorer.action_proj.weight.grad is not None and scorer.action_proj.weight.grad.abs().sum() > 0
