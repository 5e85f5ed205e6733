"""A scorer that goes wrong on deployment states: non-finite ∇F leaves those flow steps to the base's own velocity
(never a NaN action), through `select_action` and through `predict_action_chunk` with RTC, counted and warned once
per episode; a huge ∇F is capped by `guidance.max_norm`."""

from __future__ import annotations

import logging

import pytest
import torch

from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot_prefflow.guidance_config import GuidanceConfig

from ..conftest import make_policy


def poison(policy, value: float) -> None:
    with torch.no_grad():
        for p in policy.scorer.parameters():
            p.fill_(value)


@pytest.fixture
def nan_policy(base_dir):
    policy = make_policy(base_dir, guidance=GuidanceConfig(weight=1.0))
    poison(policy, float("nan"))
    return policy


def test_nan_scorer_through_select_action_gives_the_bases_actions_warned_once_per_episode(
        nan_policy, base_dir, batch, caplog):
    unguided = make_policy(base_dir, guidance=GuidanceConfig(weight=0.0))
    steps = nan_policy.config.n_action_steps
    with caplog.at_level(logging.WARNING, logger="lerobot_prefflow.policies.prefflow.modeling_prefflow"):
        for policy in (nan_policy, unguided):
            policy.reset()
        torch.manual_seed(3)
        got = torch.stack([nan_policy.select_action(batch) for _ in range(2 * steps)])  # two chunks
        torch.manual_seed(3)
        want = torch.stack([unguided.select_action(batch) for _ in range(2 * steps)])
    assert torch.isfinite(got).all() and torch.equal(got, want)
    flow_steps = nan_policy.config.num_inference_steps or nan_policy.backbone.num_inference_steps
    assert nan_policy.non_finite_steps_this_episode == 2 * batch["observation.state"].shape[0] * flow_steps
    warnings = [r for r in caplog.records if "non-finite" in r.getMessage()]
    assert len(warnings) == 1
    nan_policy.reset()
    assert nan_policy.non_finite_steps_this_episode == 0
    with caplog.at_level(logging.WARNING):
        nan_policy.select_action(batch)
    assert len([r for r in caplog.records if "non-finite" in r.getMessage()]) == 2  # the next episode warns again


def test_nan_scorer_under_rtc_gives_the_bases_rtc_chunk(nan_policy, base_dir, batch):
    unguided = make_policy(base_dir, guidance=GuidanceConfig(weight=0.0))
    for policy in (nan_policy, unguided):
        policy.config.rtc_config = RTCConfig(execution_horizon=10)  # as lerobot-rollout --inference.type=rtc
        policy.init_rtc_processor()
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(7))
    prev = torch.randn(10, 4, generator=torch.Generator().manual_seed(8))
    kw = {"inference_delay": 3, "prev_chunk_left_over": prev}
    got = nan_policy.predict_action_chunk(batch, noise=noise.clone(), **kw)
    want = unguided.predict_action_chunk(batch, noise=noise.clone(), **kw)
    assert torch.isfinite(got).all() and torch.equal(got, want)
    assert nan_policy.last_guidance_stats.non_finite_steps > 0


def test_huge_gradient_is_capped_per_flow_step(base_dir, batch):
    capped = make_policy(base_dir, guidance=GuidanceConfig(weight=1e6, max_norm=0.5))
    unguided = make_policy(base_dir, guidance=GuidanceConfig(weight=0.0))
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(1))
    got = capped.predict_action_chunk(batch, noise=noise.clone())
    want = unguided.predict_action_chunk(batch, noise=noise.clone())
    stats = capped.last_guidance_stats
    flow_steps = capped.config.num_inference_steps or capped.backbone.num_inference_steps
    assert torch.isfinite(got).all() and stats.non_finite_steps == 0
    assert stats.clipped_steps == 4 * flow_steps  # every sample at every step hit the cap
    # the cap bounds each flow step's push to dt·cap (T·dt = 1 in all); on this base the whole chunk moved less
    moved = (got - want).flatten(1).norm(dim=1)
    assert (moved > 0).all() and (moved <= 0.5 + 1e-4).all()
