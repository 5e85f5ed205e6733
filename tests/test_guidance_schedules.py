"""Guidance over several flow steps: each schedule's closed form on a quadratic scorer, λ = 0 bit-identical to pi05
under every schedule, the post-hoc step, normalised steps, the gradient through the velocity field, bad input."""

from __future__ import annotations

import pytest
import torch

from lerobot_prefflow.backbones.pi05 import PI05Backbone
from lerobot_prefflow.guidance import Guidance, GuidanceStats, make_guided_denoise_fn, sample_guided_chunk
from lerobot_prefflow.guidance_config import GuidanceConfig
from lerobot_prefflow.guidance_schedule import SCHEDULES, GuidanceSchedule
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

from .conftest import make_policy
from .test_guidance import TargetScorer

T = 10
TARGET = torch.full((1, 10, 4), 0.7)
EXPECTED_WEIGHTS = {
    "constant": [1.0] * T,
    "ramp": [(i + 1) / T for i in range(T)],
    "last": [0.0] * 7 + [1.0] * 3,
    "custom": [0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0],
    "posthoc": [0.0] * T,
}


def schedule(kind: str) -> GuidanceSchedule:
    return GuidanceSchedule(kind, last_steps=3, step_weights=tuple(EXPECTED_WEIGHTS["custom"]))


def config_fields(kind: str) -> dict:
    return {"schedule": kind, "last_steps": 3, "step_weights": EXPECTED_WEIGHTS["custom"]}


def closed_form_gradient(clean: torch.Tensor) -> torch.Tensor:
    """∇F of F(a) = −‖a − target‖² / K."""
    return -2.0 * (clean - TARGET) / TARGET.shape[1]


@pytest.mark.parametrize("kind", SCHEDULES)
def test_schedule_weights(kind):
    assert schedule(kind).weights(T) == pytest.approx(EXPECTED_WEIGHTS[kind])
    if kind != "custom":  # at one flow step every schedule but `custom` guides that step with the full λ, or after it
        one_step = GuidanceSchedule(kind, last_steps=1)
        assert one_step.weights(1) == ([0.0] if kind == "posthoc" else [1.0])


@pytest.mark.parametrize("kind", SCHEDULES)
def test_lambda_zero_is_bit_identical_to_pi05_under_every_schedule(base_dir, batch, kind):
    policy = make_policy(base_dir, guidance=GuidanceConfig(weight=0.0, **config_fields(kind)))
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(11))
    with torch.inference_mode():
        got = policy.predict_action_chunk(batch, noise=noise.clone())
        expected = policy.base.predict_action_chunk(batch, noise=noise.clone())
    assert torch.equal(got, expected)


@pytest.mark.parametrize("kind", ["constant", "ramp", "last", "custom"])
def test_every_flow_step_follows_its_schedules_closed_form(policy, batch, kind):
    """v' = v − λ·w_i·∇F(â0) at step i (t = 1 − i/T) on the first K steps and real dims, v elsewhere."""
    backbone = PI05Backbone(policy.base)
    lam = 0.8
    with torch.inference_mode():  # as lerobot-eval calls it
        encoded = backbone.encode(batch)
        fn = make_guided_denoise_fn(backbone, encoded, TargetScorer(TARGET), Guidance(lam, 10, schedule(kind)), T)
        for i, w in enumerate(EXPECTED_WEIGHTS[kind]):
            x_t = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(i))
            t = torch.full((4,), 1.0 - i / T)
            v = backbone.velocity(encoded, x_t, t)
            got = fn(x_t, t, i)
            expected = v.clone()
            clean = x_t[:, :10, :4] - t[:, None, None] * v[:, :10, :4]
            expected[:, :10, :4] = v[:, :10, :4] - lam * w * closed_form_gradient(clean)
            torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
            if w == 0.0:
                assert torch.equal(got, v)


def test_posthoc_moves_the_finished_chunk_once_along_the_gradient(policy, batch):
    backbone = PI05Backbone(policy.base)
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(4))
    with torch.inference_mode():
        encoded = backbone.encode(batch)
        plain = sample_guided_chunk(backbone, encoded, TargetScorer(TARGET), Guidance(0.0, 10), noise=noise.clone())
        stats = GuidanceStats()
        moved = sample_guided_chunk(backbone, encoded, TargetScorer(TARGET),
                                    Guidance(0.5, 10, GuidanceSchedule("posthoc")), noise=noise.clone(), stats=stats)
    expected = plain.clone()
    expected[:, :10, :4] = plain[:, :10, :4] + 0.5 * closed_form_gradient(plain[:, :10, :4])
    torch.testing.assert_close(moved, expected, rtol=1e-5, atol=1e-6)
    assert len(stats.grad_norms) == 1  # the one post-hoc step; the flow itself ran unguided


def test_at_one_flow_step_the_constant_schedule_is_the_posthoc_step(policy, batch):
    backbone = PI05Backbone(policy.base)
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        encoded = backbone.encode(batch)
        chunks = [sample_guided_chunk(backbone, encoded, TargetScorer(TARGET), Guidance(0.5, 10, GuidanceSchedule(k)),
                                      noise=noise.clone(), num_steps=1) for k in ("constant", "posthoc")]
    torch.testing.assert_close(chunks[0], chunks[1], rtol=1e-5, atol=1e-6)


def test_normalised_guidance_takes_steps_of_length_lambda(policy, batch):
    backbone = PI05Backbone(policy.base)
    x_t, t = torch.randn(4, 50, 32), torch.full((4,), 0.5)  # flow step 5 of T
    for scale in (0.01, 100.0):  # whatever ‖∇F‖ is
        encoded = backbone.encode(batch)
        fn = make_guided_denoise_fn(backbone, encoded, TargetScorer(TARGET, scale), Guidance(0.3, 10, normalize=True),
                                    T)
        delta = fn(x_t, t, 5) - backbone.velocity(encoded, x_t, t)
        torch.testing.assert_close(delta.flatten(1).norm(dim=1), torch.full((4,), 0.3), rtol=1e-5, atol=1e-6)


def test_guidance_through_the_velocity_field_is_the_gradient_of_f_of_the_clean_estimate(policy, batch):
    """d/dx_t F(x_t − t·v(x_t, t)), by autograd here, against the policy's DPS-style step (inside inference mode)."""
    backbone = PI05Backbone(policy.base)
    x_t, t = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(6)), torch.full((4,), 0.7)  # step 3
    encoded = backbone.encode(batch)
    x = x_t.clone().requires_grad_(True)
    with torch.enable_grad():
        v = backbone.velocity(encoded, x, t)
        clean = x[:, :10, :4] - t[:, None, None] * v[:, :10, :4]
        (grad,) = torch.autograd.grad(TargetScorer(TARGET)(None, None, clean).sum(), x)
    expected = v.detach().clone()
    expected[:, :, :4] -= 0.6 * grad[:, :, :4]
    with torch.inference_mode():
        encoded = backbone.encode(batch)
        dps = make_guided_denoise_fn(backbone, encoded, TargetScorer(TARGET), Guidance(0.6, 10, through_velocity=True),
                                     T)(x_t, t, 3)
        qgf = make_guided_denoise_fn(backbone, encoded, TargetScorer(TARGET), Guidance(0.6, 10), T)(x_t, t, 3)
    torch.testing.assert_close(dps, expected, rtol=1e-4, atol=1e-5)
    assert (dps[:, 10:, :4] != v.detach()[:, 10:, :4]).any()  # through v, every chunk step moves
    assert not torch.allclose(dps, qgf, atol=1e-4)


def test_the_policy_runs_each_schedule_and_records_a_norm_per_flow_step(base_dir, batch):
    policy = make_policy(base_dir, guidance=GuidanceConfig(schedule="last", last_steps=3))
    with torch.inference_mode():
        policy.predict_action_chunk(batch)
    norms = [n.tolist() for n in policy.last_guidance_stats.grad_norms]
    assert len(norms) == policy.backbone.num_inference_steps
    assert all(v != v for n in norms[:-3] for v in n)  # NaN: those steps were not guided
    assert all(v > 0 for n in norms[-3:] for v in n)
    policy = make_policy(base_dir, guidance=GuidanceConfig(gradient="through_velocity"))
    with torch.inference_mode():
        assert torch.isfinite(policy.predict_action_chunk(batch)).all()


@pytest.mark.parametrize(("fields", "steps", "message"), [
    ({"schedule": "cosine"}, None, "constant, ramp, last, custom, posthoc"),
    ({"schedule": "last", "last_steps": 0}, None, "n ≥ 1"),
    ({"schedule": "last", "last_steps": 5}, 3, "takes 3"),
    ({"schedule": "custom"}, None, "one weight per flow step"),
    ({"schedule": "custom", "step_weights": [1.0, -0.5]}, None, "≥ 0"),
    ({"schedule": "custom", "step_weights": [1.0, 1.0]}, 3, "3 flow steps"),
    ({"weight": -1.0}, None, r"`guidance\.weight`"),
    ({"gradient": "jacobian"}, None, "through_velocity"),
    ({"gradient": "through_velocity", "compile": True}, None, r"`guidance\.compile`"),
])
def test_bad_guidance_settings_are_refused_at_config_time(base_dir, fields, steps, message):
    with pytest.raises(ValueError, match=message):
        PrefflowConfig(base_path=str(base_dir), device="cpu", guidance=GuidanceConfig(**fields),
                       num_inference_steps=steps)


def test_a_schedule_longer_than_the_bases_sampler_is_refused(base_dir):
    with pytest.raises(ValueError, match="the base samples with 10 steps"):
        make_policy(base_dir, guidance=GuidanceConfig(schedule="last", last_steps=11))
