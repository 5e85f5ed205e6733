"""Inverting the base's discrete Euler sampler: which initial noise makes the frozen flow produce a given chunk.

FlowDAgger (microsoft/FlowDAgger, `flowdagger_pi05/flow_matching_inverter.py`, method `perstep_fp`) maps an
expert's chunk back to the noise the sampler must start from, then trains a steering network to predict that
noise. The map inverted here is the sampler itself, not the continuous ODE, so that the noise re-samples the chunk
up to the fixed-point error (plain reverse Euler only approximates the ODE and drifts by O(dt) per step).

Convention (NOISE_AT_1, LeRobot's `euler_integrate`, pi0/pi05/SmolVLA): t runs from 1 (noise) to 0 (action) in
N steps, dt = −1/N, t_i = 1 + i·dt, and

    x_{i+1} = x_i + dt · v(x_i, t_i)            i = 0 … N−1, x_0 = noise, x_N = the chunk.

Inversion walks back from x_N. Each step solves the implicit equation x_i = x_{i+1} − dt · v(x_i, t_i) by
fixed-point iteration, seeded with the plain reverse-Euler guess (velocity read at the known, cleaner point):

    x_i^(0)   = x_{i+1} − dt · v(x_{i+1}, t_{i+1})      (t_N = 0)
    x_i^(j+1) = x_{i+1} − dt · v(x_i^(j), t_i)          j = 0 … fp_iters−1

It converges when |dt|·Lip_x(v) < 1 (contraction factor ≈ 0.1-0.3 per iteration at dt = 0.1, FlowDAgger's
docstring); `fp_iters = 0` is plain reverse Euler. Nothing here knows the base: `velocity_fn(x_t, t)` takes t as
a (B,) float32 tensor, exactly as `euler_integrate` calls its `denoise_fn` (`backbones.registry.make_backbone`
gives every backbone in this time).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

VelocityFn = Callable[[Tensor, Tensor], Tensor]


def _time(step: int, num_steps: int, batch_size: int, device: torch.device) -> Tensor:
    """t_i = 1 + i·dt as `euler_integrate` computes it (Python float arithmetic, then float32), shape (B,)."""
    return torch.full((batch_size,), 1.0 + step * (-1.0 / num_steps), dtype=torch.float32, device=device)


def euler_sample(velocity_fn: VelocityFn, noise: Tensor, num_steps: int) -> Tensor:
    """x_N from x_0 = `noise`: the forward Euler sampler, the same arithmetic as LeRobot's `euler_integrate`
    without RTC (bit for bit; tests/test_inversion.py checks it), so a noise that inverts a chunk here
    re-samples it in deployment."""
    if num_steps <= 0:
        raise ValueError(f"euler_sample: num_steps must be > 0, got {num_steps}.")
    dt = -1.0 / num_steps
    x_t = noise
    for step in range(num_steps):
        x_t = x_t + dt * velocity_fn(x_t, _time(step, num_steps, x_t.shape[0], x_t.device))
    return x_t


def invert_euler_perstep_fp(velocity_fn: VelocityFn, x0: Tensor, num_steps: int, fp_iters: int = 5) -> Tensor:
    """The noise x_0 whose `euler_sample` over `num_steps` steps is the chunk `x0` (named for its flow time t = 0).

    Args:
        velocity_fn: v(x_t, t) → same shape as x_t; t is (B,) float32 in the NOISE_AT_1 convention.
        x0: (B, …) the clean chunk to invert (the base's normalised, padded action coordinates).
        num_steps: N, the sampler's step count (the base's `num_inference_steps`); a different N inverts another
            map.
        fp_iters: fixed-point iterations per step (FlowDAgger's `fp_per_step`, default 5); 0 = reverse Euler.

    Returns:
        (B, …) noise, same shape and dtype as `x0`. Each sample is inverted independently; rows whose fixed-point
        iteration does not converge come back inaccurate, not as an error, so callers re-sample and threshold
        the reconstruction error (FlowDAgger's `--inversion_mse_threshold`).
    """
    if num_steps <= 0:
        raise ValueError(f"invert_euler_perstep_fp: num_steps must be > 0, got {num_steps}.")
    if fp_iters < 0:
        raise ValueError(f"invert_euler_perstep_fp: fp_iters must be ≥ 0, got {fp_iters}.")
    dt = -1.0 / num_steps
    batch_size, device = x0.shape[0], x0.device
    x_next = x0  # x_{i+1}, starting from x_N
    for step in reversed(range(num_steps)):
        # Reverse-Euler seed: the velocity at the point we already know, at its own time t_{i+1}.
        x_t = x_next - dt * velocity_fn(x_next, _time(step + 1, num_steps, batch_size, device))
        t = _time(step, num_steps, batch_size, device)
        for _ in range(fp_iters):
            x_t = x_next - dt * velocity_fn(x_t, t)
        x_next = x_t
    return x_next
