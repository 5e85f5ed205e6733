"""Guidance in both flow time conventions: the closed form of one guided step on a quadratic scorer, and a
NOISE_AT_0 backbone, adapted once to LeRobot's `euler_integrate` time (`as_noise_at_1`, what
`backbones.registry.make_backbone` applies), guided exactly as its NOISE_AT_0 update would be."""

from __future__ import annotations

import pytest
import torch

from lerobot_prefflow.backbones.protocol import (
    NOISE_AT_0,
    NOISE_AT_1,
    EncodedObservation,
    as_noise_at_1,
    clean_estimate,
)
from lerobot_prefflow.guidance import (
    Guidance,
    guide_velocity,
    make_guided_denoise_fn,
    rerank_chunks,
    sample_guided_chunk,
)
from lerobot_prefflow.guidance_schedule import GuidanceSchedule

from .test_guidance import TargetScorer

B, H, PADDED, A, K, LAM = 2, 6, 5, 3, 4, 0.3
TARGET = torch.linspace(-0.5, 0.5, K * A).view(1, K, A)


def quadratic_gradient(actions: torch.Tensor) -> torch.Tensor:
    """∇ of F(a) = −½‖a − c‖²."""
    return TARGET - actions


def test_one_guided_step_has_the_closed_form():
    g = torch.Generator().manual_seed(0)
    x, v = torch.randn(B, H, PADDED, generator=g), torch.randn(B, H, PADDED, generator=g)
    t = torch.tensor([0.7, 0.2])
    guided, *_ = guide_velocity(quadratic_gradient, x, t, v, K, A, LAM, offset=1)
    clean = x - t[:, None, None] * v
    expected = v.clone()  # dt < 0 moves x along −v: minus λ∇F
    expected[:, 1:1 + K, :A] = v[:, 1:1 + K, :A] - LAM * (TARGET - clean[:, 1:1 + K, :A])
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-6)


class PointFlow:
    """A toy backbone whose exact flow carries any noise to `goal` in either convention."""

    chunk_size, padded_action_dim, action_dim, conditioning_dim, num_inference_steps = H, PADDED, A, A, 5
    device = torch.device("cpu")

    def __init__(self, convention: str, goal: torch.Tensor):
        self.time_convention, self.goal = convention, goal

    def encode(self, batch=None) -> EncodedObservation:
        return EncodedObservation(torch.zeros(B, 1, A), torch.ones(B, 1, dtype=torch.bool), None)

    def velocity(self, encoded, x_t, t):
        sigma = (t if self.time_convention == NOISE_AT_1 else 1 - t)[:, None, None]
        v_noise_at_1 = (x_t - self.goal) / sigma  # x_t = σ·noise + (1 − σ)·goal
        return v_noise_at_1 if self.time_convention == NOISE_AT_1 else -v_noise_at_1

    def sample_noise(self, batch_size, device):
        return torch.randn(batch_size, H, PADDED, generator=torch.Generator().manual_seed(5))

    def repeat(self, encoded, n):
        return EncodedObservation(encoded.tokens.repeat_interleave(n, 0), encoded.mask.repeat_interleave(n, 0), None)


def test_the_adapted_noise_at_0_step_is_the_noise_at_0_guided_step():
    """A NOISE_AT_0 state (t₀, v₀) seen in NOISE_AT_1 time (t₁ = 1 − t₀, v₁ = −v₀) has the clean estimate
    x + (1 − t₀)·v₀, and the guided Euler step of the adapted backbone (dt = −1/T) lands where NOISE_AT_0's own
    guided step (v₀ + λ∇F, dt = +1/T) does."""
    goal = torch.randn(1, H, PADDED, generator=torch.Generator().manual_seed(1))
    at0 = PointFlow(NOISE_AT_0, goal)
    adapted = as_noise_at_1(at0)
    x, t0, h = torch.randn(B, H, PADDED, generator=torch.Generator().manual_seed(3)), torch.tensor([0.4, 0.7]), 0.2
    v0 = at0.velocity(None, x, t0)
    torch.testing.assert_close(clean_estimate(x, 1 - t0, adapted.velocity(None, x, 1 - t0)),
                               x + (1 - t0)[:, None, None] * v0)
    g1 = make_guided_denoise_fn(adapted, at0.encode(), TargetScorer(TARGET), Guidance(LAM, K), 5)(x, 1 - t0, 0)
    g0 = v0.clone()
    clean0 = x + (1 - t0)[:, None, None] * v0
    g0[:, :K, :A] += LAM * torch.func.grad(lambda a: TargetScorer(TARGET)(None, None, a).sum())(clean0[:, :K, :A])
    torch.testing.assert_close(x - h * g1, x + h * g0, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("schedule", [GuidanceSchedule(), GuidanceSchedule("last", last_steps=2)])
def test_a_noise_at_0_backbone_is_sampled_time_reversed(schedule):
    goal = torch.randn(1, H, PADDED, generator=torch.Generator().manual_seed(2))
    at0, at1 = PointFlow(NOISE_AT_0, goal), PointFlow(NOISE_AT_1, goal)
    assert as_noise_at_1(at1) is at1 and as_noise_at_1(at0).time_convention == NOISE_AT_1
    adapted = as_noise_at_1(at0)  # once, as `make_backbone` does
    noise = at0.sample_noise(B, at0.device)
    scorer = TargetScorer(TARGET)
    plain = sample_guided_chunk(adapted, at0.encode(), scorer, Guidance(0.0, K), noise=noise.clone())
    torch.testing.assert_close(plain, goal.expand(B, -1, -1), rtol=0, atol=1e-5)  # the flow reaches its goal
    guidance = Guidance(2.0, K, schedule=schedule)
    reversed_ = sample_guided_chunk(adapted, at0.encode(), scorer, guidance, noise=noise.clone())
    twin = sample_guided_chunk(at1, at1.encode(), scorer, guidance, noise=noise.clone())
    torch.testing.assert_close(reversed_, twin, rtol=0, atol=1e-5)
    assert (reversed_[:, :K, :A] - TARGET).square().sum() < (plain[:, :K, :A] - TARGET).square().sum()
    chunks, _ = rerank_chunks(adapted, at0.encode(), scorer, 2, K, noise=torch.cat([noise, noise]))
    torch.testing.assert_close(chunks, goal.expand(B, -1, -1), rtol=0, atol=1e-5)


def test_a_backbone_in_another_time_is_refused_unadapted():
    at0 = PointFlow(NOISE_AT_0, torch.zeros(1, H, PADDED))
    with pytest.raises(ValueError, match="as_noise_at_1"):
        sample_guided_chunk(at0, at0.encode(), TargetScorer(TARGET), Guidance(1.0, K))


def test_an_unknown_convention_is_refused_naming_the_known_ones():
    with pytest.raises(ValueError, match="noise_at_1, noise_at_0"):
        as_noise_at_1(PointFlow("data_at_1", torch.zeros(1, H, PADDED)))
