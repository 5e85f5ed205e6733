"""`lerobot_prefflow.inversion`: the forward sampler is LeRobot's `euler_integrate` bit for bit; a linear field,
whose Euler map is exactly invertible, round-trips to float precision; a nonlinear field round-trips within the
fixed-point error; and `fp_iters=0` is plain reverse Euler. All in float64 or float32 on CPU, in milliseconds."""

from __future__ import annotations

import pytest
import torch

from lerobot.policies.common.flow_matching import euler_integrate

from lerobot_prefflow.inversion import euler_sample, invert_euler_perstep_fp

B, H, D = 3, 6, 4


def linear_field(dtype=torch.float64):
    """v(x, t) = (A + t·C) x + b: time-dependent, with ‖dt·(A + tC)‖ ≈ 0.05 at N = 10, so 5 iterations contract
    the per-step error by ~1e-8."""
    g = torch.Generator().manual_seed(0)
    a = (torch.randn(D, D, generator=g, dtype=dtype) * 0.3)
    c = (torch.randn(D, D, generator=g, dtype=dtype) * 0.2)
    b = torch.randn(D, generator=g, dtype=dtype)

    def velocity(x, t):
        return x @ (a + t[:, None, None].to(dtype) * c).transpose(-1, -2) + b

    return velocity


def mlp_field():
    """A small random tanh MLP of (x, t), per chunk step: nonlinear in x and t."""
    torch.manual_seed(1)
    net = torch.nn.Sequential(torch.nn.Linear(D + 1, 32), torch.nn.Tanh(), torch.nn.Linear(32, D))

    def velocity(x, t):
        return net(torch.cat([x, t[:, None, None].expand(*x.shape[:2], 1)], dim=-1))

    return velocity


def test_euler_sample_is_lerobots_euler_integrate_bit_for_bit():
    velocity, noise = mlp_field(), torch.randn(B, H, D, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        assert torch.equal(euler_sample(velocity, noise, 10), euler_integrate(velocity, noise, 10))
        assert torch.equal(euler_sample(velocity, noise, 7), euler_integrate(velocity, noise, 7))


@pytest.mark.parametrize("num_steps", [10, 25])
def test_linear_field_round_trips_to_float_precision(num_steps):
    velocity = linear_field()
    x0 = torch.randn(B, H, D, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    noise = invert_euler_perstep_fp(velocity, x0, num_steps, fp_iters=5)
    assert (euler_sample(velocity, noise, num_steps) - x0).abs().max() < 1e-5
    # and the other way round: the inverse of a sample is its noise
    eps = torch.randn(B, H, D, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    assert (invert_euler_perstep_fp(velocity, euler_sample(velocity, eps, num_steps), num_steps) - eps).abs().max() \
        < 1e-5


def test_linear_field_matches_the_closed_form_inverse():
    """x_{i+1} = (I + dt·M_i) x_i + dt·b, so x_i = (I + dt·M_i)^{-1} (x_{i+1} − dt·b), M_i = A + t_i·C."""
    velocity, n = linear_field(), 10
    x0 = torch.randn(B, H, D, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    eye = torch.eye(D, dtype=torch.float64)
    dt = -1.0 / n
    expected = x0
    for step in reversed(range(n)):
        t = torch.full((1,), 1.0 + step * dt, dtype=torch.float32)
        m = velocity(eye[None], t)[0] - velocity(torch.zeros(1, D, D, dtype=torch.float64), t)[0]  # rows e_k·Mᵀ
        b = velocity(torch.zeros(1, 1, D, dtype=torch.float64), t)[0, 0]
        expected = torch.linalg.solve(eye + dt * m.T, (expected - dt * b).unsqueeze(-1)).squeeze(-1)
    got = invert_euler_perstep_fp(velocity, x0, n, fp_iters=8)
    torch.testing.assert_close(got, expected, atol=1e-9, rtol=0)


def test_nonlinear_field_round_trips_and_fixed_point_beats_reverse_euler():
    velocity, n = mlp_field(), 10
    x0 = torch.randn(B, H, D, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        fp_error = (euler_sample(velocity, invert_euler_perstep_fp(velocity, x0, n, 5), n) - x0).abs().max()
        naive_error = (euler_sample(velocity, invert_euler_perstep_fp(velocity, x0, n, 0), n) - x0).abs().max()
    assert fp_error < 1e-4
    assert naive_error > 100 * fp_error  # reverse Euler only approximates the ODE: O(dt) per step


def test_zero_iterations_is_plain_reverse_euler():
    """FlowDAgger's `euler_reverse`: from t = 0 up to t = 1, x ← x + v(x, t)/N, the velocity read where x is."""
    velocity, n = mlp_field(), 10
    x0 = torch.randn(B, H, D, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        x = x0
        for k in range(n):
            x = x + (1.0 / n) * velocity(x, torch.full((B,), k / n))
        torch.testing.assert_close(invert_euler_perstep_fp(velocity, x0, n, fp_iters=0), x, atol=1e-6, rtol=0)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="num_steps"):
        invert_euler_perstep_fp(mlp_field(), torch.zeros(B, H, D), 0)
    with pytest.raises(ValueError, match="fp_iters"):
        invert_euler_perstep_fp(mlp_field(), torch.zeros(B, H, D), 10, fp_iters=-1)
