"""Guidance in both flow time conventions: the closed form of one guided step on a quadratic scorer, and a
NOISE_AT_0 backbone sampled time-reversed through LeRobot's `euler_integrate`."""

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
from lerobot_prefflow.guidance import Guidance, guide_velocity, rerank_chunks, sample_guided_chunk
from lerobot_prefflow.guidance_schedule import GuidanceSchedule

from .test_guidance import TargetScorer

B, H, PADDED, A, K, LAM = 2, 6, 5, 3, 4, 0.3
TARGET = torch.linspace(-0.5, 0.5, K * A).view(1, K, A)


def quadratic_gradient(actions: torch.Tensor) -> torch.Tensor:
    """∇ of F(a) = −½‖a − c‖²."""
    return TARGET - actions


@pytest.mark.parametrize("convention", [NOISE_AT_1, NOISE_AT_0])
def test_one_guided_step_has_the_closed_form(convention):
    g = torch.Generator().manual_seed(0)
    x, v = torch.randn(B, H, PADDED, generator=g), torch.randn(B, H, PADDED, generator=g)
    t = torch.tensor([0.7, 0.2])
    guided, *_ = guide_velocity(quadratic_gradient, x, t, v, K, A, LAM, offset=1, convention=convention)
    tt = t[:, None, None]
    clean = x - tt * v if convention == NOISE_AT_1 else x + (1 - tt) * v
    sign = -1.0 if convention == NOISE_AT_1 else 1.0  # dt < 0 (NOISE_AT_1) moves x along −v
    expected = v.clone()
    expected[:, 1:1 + K, :A] = v[:, 1:1 + K, :A] + sign * LAM * (TARGET - clean[:, 1:1 + K, :A])
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-6)


def test_both_conventions_take_the_same_guided_euler_step():
    """The same state written in each convention (t₀ = 1 − t₁, v₀ = −v₁) has the same clean estimate, and the
    guided Euler steps (dt = −1/T and +1/T) land on the same point."""
    g = torch.Generator().manual_seed(1)
    x, v1 = torch.randn(B, H, PADDED, generator=g), torch.randn(B, H, PADDED, generator=g)
    t1, h = torch.tensor([0.6, 0.3]), 0.1
    torch.testing.assert_close(clean_estimate(x, t1, v1, NOISE_AT_1), clean_estimate(x, 1 - t1, -v1, NOISE_AT_0))
    g1, *_ = guide_velocity(quadratic_gradient, x, t1, v1, K, A, LAM, convention=NOISE_AT_1)
    g0, *_ = guide_velocity(quadratic_gradient, x, 1 - t1, -v1, K, A, LAM, convention=NOISE_AT_0)
    torch.testing.assert_close(x - h * g1, x + h * g0)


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


@pytest.mark.parametrize("schedule", [GuidanceSchedule(), GuidanceSchedule("last", last_steps=2)])
def test_a_noise_at_0_backbone_is_sampled_time_reversed(schedule):
    goal = torch.randn(1, H, PADDED, generator=torch.Generator().manual_seed(2))
    at0, at1 = PointFlow(NOISE_AT_0, goal), PointFlow(NOISE_AT_1, goal)
    assert as_noise_at_1(at1) is at1 and as_noise_at_1(at0).time_convention == NOISE_AT_1
    noise = at0.sample_noise(B, at0.device)
    scorer = TargetScorer(TARGET)
    plain = sample_guided_chunk(at0, at0.encode(), scorer, Guidance(0.0, K), noise=noise.clone())
    torch.testing.assert_close(plain, goal.expand(B, -1, -1), rtol=0, atol=1e-5)  # the flow reaches its goal
    guidance = Guidance(2.0, K, schedule=schedule)
    reversed_ = sample_guided_chunk(at0, at0.encode(), scorer, guidance, noise=noise.clone())
    twin = sample_guided_chunk(at1, at1.encode(), scorer, guidance, noise=noise.clone())
    torch.testing.assert_close(reversed_, twin, rtol=0, atol=1e-5)
    assert (reversed_[:, :K, :A] - TARGET).square().sum() < (plain[:, :K, :A] - TARGET).square().sum()
    chunks, _ = rerank_chunks(at0, at0.encode(), scorer, 2, K, noise=torch.cat([noise, noise]))
    torch.testing.assert_close(chunks, goal.expand(B, -1, -1), rtol=0, atol=1e-5)


def test_an_unknown_convention_is_refused_naming_the_known_ones():
    with pytest.raises(ValueError, match="noise_at_1, noise_at_0"):
        as_noise_at_1(PointFlow("data_at_1", torch.zeros(1, H, PADDED)))
