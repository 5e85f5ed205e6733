"""Preference-guided flow sampling: QGF's update with the preference gradient (paper Eq. "guided-sampler").

In pi05's convention t runs from 1 (noise) to 0 (action), x_t = t·noise + (1 − t)·a and dt = −1/T, so:

    â0  = x_t − t·v                      one-Euler-step estimate of the clean chunk
    v'  = v − λ·∇_a F(s, â0[:, :K, :A])  minus, because dt < 0 moves x along −v

v is treated as a constant (no gradient through the frozen velocity field: QGF's identity-Jacobian choice); only
the first K steps and the real action dims receive guidance; λ = 0 returns v untouched, so the sampler is then
bit-identical to pi05's. The loop itself is LeRobot's `euler_integrate`; this module only supplies its `denoise_fn`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from lerobot.policies.common.flow_matching import euler_integrate

from .backbones.protocol import EncodedObservation, FlowBackbone
from .scoring import KeysValues, Scorer, score_and_gradient


@dataclass
class GuidanceStats:
    """What happened during one guided chunk, for logging and plots."""

    grad_norms: list[Tensor] = field(default_factory=list)  # per flow step, (B,)
    non_finite_steps: int = 0  # (sample, step) pairs left unguided because ∇F was not finite
    clipped_steps: int = 0  # (sample, step) pairs whose guidance norm was capped


def preference_gradient(
    scorer: Scorer, context: Tensor, context_mask: Tensor, actions: Tensor,
    keys_values: KeysValues | None = None,
) -> Tensor:
    """∇_a F(s, a) for actions (B, K, A), computed even inside `torch.inference_mode()` (lerobot-eval uses it).

    Inference-mode tensors cannot enter an autograd graph, so those are cloned outside inference mode.
    """
    def usable(t: Tensor) -> Tensor:
        return t.clone() if t.is_inference() else t

    with torch.inference_mode(False), torch.enable_grad():
        _, grads = score_and_gradient(
            scorer, usable(context), usable(context_mask), actions.clone(), create_graph=False,
            keys_values=keys_values,
        )
    return grads


def guide_velocity(
    gradient: Callable[[Tensor], Tensor], x_t: Tensor, t: Tensor, v: Tensor, scored_steps: int, action_dim: int,
    guidance_weight: float | Tensor, max_guidance_norm: float | Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One flow step's guidance: v' = v − λ·∇F(â0), â0 = x_t − t·v, on the first K steps and real dims only.

    `gradient(â0[:, :K, :A])` returns ∇F; v is a constant. λ is a scalar or one weight per real action dim (A,).
    A sample whose step is not finite is left unguided; with `max_guidance_norm` each sample's step λ·∇F is scaled
    down to at most that norm.

    Returns:
        v' (B, H, padded_A), ‖∇F‖ per sample (NaN where not finite), finite (B,) and clipped (B,) flags.
    """
    k, a = scored_steps, action_dim
    clean = x_t[:, :k, :a] - t[:, None, None] * v[:, :k, :a]
    grads = gradient(clean)
    step = guidance_weight * grads
    finite = torch.isfinite(step).flatten(1).all(dim=1)
    step = torch.where(finite[:, None, None], step, torch.zeros_like(step))
    clipped = torch.zeros_like(finite)
    if max_guidance_norm is not None:
        norms = step.flatten(1).norm(dim=1)
        clipped = norms > max_guidance_norm
        step = step * (max_guidance_norm / norms.clamp_min(1e-12)).clamp(max=1.0)[:, None, None]
    guided = v.clone()
    guided[:, :k, :a] = v[:, :k, :a] - step.to(v.dtype)
    grad_norms = torch.where(finite, grads.flatten(1).norm(dim=1), torch.nan)
    return guided, grad_norms, finite, clipped


class CompiledGuidance:
    """`guide_velocity` with ∇F as `torch.func.grad`, all in one `torch.compile`d graph, for `compile_guidance`.

    On CPU, eager guidance runs the scorer's ~25 small ops, their backward and ~15 ops around them one by one, and
    that dispatch overhead, not arithmetic, is its cost (docs/benchmarks.md). One graph fuses all of it. λ and the
    norm cap enter as tensors, so changing them does not recompile; the first call per input shape compiles
    (about 20 s on 2 CPU cores; needs a C++ compiler). Matches eager autograd to float precision
    (tests/test_guidance.py).
    """

    def __init__(self, scorer: Scorer):
        from torch.func import grad

        def total_score(actions: Tensor, context: Tensor, context_mask: Tensor, *kv_flat: Tensor) -> Tensor:
            keys_values = list(zip(kv_flat[0::2], kv_flat[1::2])) if kv_flat else None
            return scorer(context, context_mask, actions, keys_values=keys_values).sum()

        score_gradient = grad(total_score)

        def step(x_t, t, v, weight, max_norm, k: int, a: int, context, context_mask, *kv_flat):
            return guide_velocity(lambda clean: score_gradient(clean, context, context_mask, *kv_flat),
                                  x_t, t, v, k, a, weight, max_norm)

        self._step = torch.compile(step, dynamic=False, fullgraph=True)

    def __call__(self, x_t: Tensor, t: Tensor, v: Tensor, scored_steps: int, action_dim: int,
                 guidance_weight: float | Tensor, max_guidance_norm: float | None, context: Tensor,
                 context_mask: Tensor,
                 keys_values: KeysValues | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        kv_flat = [kv for pair in keys_values for kv in pair] if keys_values is not None else []
        with torch.inference_mode(False), torch.enable_grad():
            weight = torch.as_tensor(guidance_weight, dtype=v.dtype, device=v.device)
            # No cap is a cap at infinity: the scale is then exactly 1, so the step is unchanged.
            max_norm = torch.tensor(float("inf") if max_guidance_norm is None else max_guidance_norm,
                                    device=v.device)
            return self._step(x_t, t, v, weight, max_norm, scored_steps, action_dim, context, context_mask,
                              *kv_flat)


def make_guided_denoise_fn(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: Scorer,
    guidance_weight: float,
    scored_steps: int,
    max_guidance_norm: float | None = None,
    stats: GuidanceStats | None = None,
    compiled: CompiledGuidance | None = None,
    guided_dims: Sequence[int] | None = None,
) -> Callable[[Tensor, Tensor], Tensor]:
    """The `denoise_fn(x_t, t) → v'` that `euler_integrate` calls once per flow step.

    `compiled` (a `CompiledGuidance` of this scorer) runs each step's guidance as one compiled graph.
    `guided_dims` (real action dims) restricts guidance to those dims; the others follow the base.
    """
    if guidance_weight == 0.0:
        return lambda x_t, t: backbone.velocity(encoded, x_t, t)

    k, a = scored_steps, backbone.action_dim
    weight: float | Tensor = guidance_weight
    if guided_dims is not None:
        weight = torch.zeros(a, device=encoded.tokens.device)
        weight[list(guided_dims)] = guidance_weight
    # The scorer's view of the state does not change across flow steps: project it (and, for our scorer, its
    # attention keys/values) once per chunk; each flow step then only runs the K action queries.
    with torch.inference_mode(False), torch.no_grad():
        context = scorer.project_context(encoded.tokens.clone())
        keys_values = scorer.precompute_keys_values(context)
        mask = encoded.mask.clone()  # cloned here, outside inference mode, so no flow step has to clone it

    def guided_velocity(x_t: Tensor, t: Tensor) -> Tensor:
        v = backbone.velocity(encoded, x_t, t)  # (B, H, padded_A), frozen
        if compiled is not None:
            guided, grad_norms, finite, clipped = compiled(x_t, t, v, k, a, weight, max_guidance_norm, context, mask,
                                                           keys_values)
        else:
            guided, grad_norms, finite, clipped = guide_velocity(
                lambda clean: preference_gradient(scorer, context, mask, clean, keys_values),
                x_t, t, v, k, a, weight, max_guidance_norm,
            )
        if stats is not None:
            stats.non_finite_steps += int((~finite).sum())
            if max_guidance_norm is not None:
                stats.clipped_steps += int(clipped.sum())
            stats.grad_norms.append(grad_norms.detach().cpu())
        return guided

    return guided_velocity


def sample_guided_chunk(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: Scorer,
    guidance_weight: float,
    scored_steps: int,
    noise: Tensor | None = None,
    num_steps: int | None = None,
    max_guidance_norm: float | None = None,
    stats: GuidanceStats | None = None,
    compiled: CompiledGuidance | None = None,
    guided_dims: Sequence[int] | None = None,
) -> Tensor:
    """Sample one chunk per observation, (B, H, padded_A), in normalised action coordinates."""
    if noise is None:
        noise = backbone.sample_noise(encoded.batch_size, encoded.tokens.device)
    denoise_fn = make_guided_denoise_fn(
        backbone, encoded, scorer, guidance_weight, scored_steps, max_guidance_norm, stats, compiled, guided_dims
    )
    with torch.no_grad():
        return euler_integrate(denoise_fn, noise, num_steps or backbone.num_inference_steps)


def rerank_chunks(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: Scorer,
    num_candidates: int,
    scored_steps: int,
    noise: Tensor | None = None,
    num_steps: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Sample N unguided candidates per observation in one batch and keep the highest-scoring one.

    Returns:
        chunks (B, H, padded_A) and all candidate scores (B, N).
    """
    b = encoded.batch_size
    repeated = backbone.repeat(encoded, num_candidates)
    if noise is None:
        noise = backbone.sample_noise(b * num_candidates, encoded.tokens.device)
    with torch.no_grad():
        candidates = euler_integrate(
            lambda x_t, t: backbone.velocity(repeated, x_t, t), noise, num_steps or backbone.num_inference_steps
        )
        context = scorer.project_context(repeated.tokens)
        scores = scorer(context, repeated.mask, candidates[:, :scored_steps, : backbone.action_dim])
    scores = scores.view(b, num_candidates)
    best = scores.argmax(dim=1)
    chunks = candidates.view(b, num_candidates, *candidates.shape[1:])[torch.arange(b), best]
    return chunks, scores
