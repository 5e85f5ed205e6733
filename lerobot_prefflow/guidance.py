"""Preference-guided flow sampling: QGF's update with the preference gradient (paper Eq. "guided-sampler").

In pi05's convention t runs from 1 (noise) to 0 (action), x_t = t·noise + (1 − t)·a and dt = −1/T, so:

    â0  = x_t − t·v                      one-Euler-step estimate of the clean chunk
    v'  = v − λ·∇_a F(s, â0[:, :K, :A])  minus, because dt < 0 moves x along −v

v is treated as a constant (no gradient through the frozen velocity field: QGF's identity-Jacobian choice); only
the first K steps and the real action dims receive guidance; λ = 0 returns v untouched, so the sampler is then
bit-identical to pi05's. The loop itself is LeRobot's `euler_integrate`; this module only supplies its `denoise_fn`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from lerobot.policies.common.flow_matching import euler_integrate

from .backbone import EncodedObservation, FlowBackbone
from .scorer import PreferenceScorer, score_and_gradient


@dataclass
class GuidanceStats:
    """What happened during one guided chunk, for logging and plots."""

    grad_norms: list[Tensor] = field(default_factory=list)  # per flow step, (B,)
    non_finite_steps: int = 0  # (sample, step) pairs left unguided because ∇F was not finite
    clipped_steps: int = 0  # (sample, step) pairs whose guidance norm was capped


GradientFn = Callable[[Tensor, Tensor, Tensor, "list[tuple[Tensor, Tensor]] | None"], Tensor]


def compiled_gradient_fn(scorer: PreferenceScorer) -> GradientFn:
    """∇_a F as one `torch.compile`d function (`torch.func.grad` of the summed score), for guidance.

    Eager autograd runs the scorer's ~25 small ops and their backward one by one; on CPU that dispatch overhead,
    not arithmetic, is most of the guidance cost (see docs/benchmarks.md). Compiling fuses forward and backward.
    The first call per input shape compiles (20 s on 2 CPU cores, needs a C++ compiler); the
    result matches eager autograd to float precision (tests/test_guidance.py).
    """
    from torch.func import grad

    def total_score(actions: Tensor, context: Tensor, context_mask: Tensor, *kv_flat: Tensor) -> Tensor:
        keys_values = list(zip(kv_flat[0::2], kv_flat[1::2])) if kv_flat else None
        return scorer(context, context_mask, actions, keys_values=keys_values).sum()

    compiled = torch.compile(grad(total_score), dynamic=False, fullgraph=True)

    def gradient(actions, context, context_mask, keys_values=None):
        kv_flat = [t for pair in keys_values for t in pair] if keys_values is not None else []
        return compiled(actions, context, context_mask, *kv_flat)

    return gradient


def preference_gradient(
    scorer: PreferenceScorer, context: Tensor, context_mask: Tensor, actions: Tensor,
    keys_values: list[tuple[Tensor, Tensor]] | None = None, gradient_fn: GradientFn | None = None,
) -> Tensor:
    """∇_a F(s, a) for actions (B, K, A), computed even inside `torch.inference_mode()` (lerobot-eval uses it).

    Inference-mode tensors cannot enter an autograd graph, so those are cloned outside inference mode.
    `gradient_fn` (for example `compiled_gradient_fn(scorer)`) replaces eager autograd.
    """
    def usable(t: Tensor) -> Tensor:
        return t.clone() if t.is_inference() else t

    with torch.inference_mode(False), torch.enable_grad():
        if gradient_fn is not None:
            return gradient_fn(actions.clone(), usable(context), usable(context_mask), keys_values)
        _, grads = score_and_gradient(
            scorer, usable(context), usable(context_mask), actions.clone(), create_graph=False,
            keys_values=keys_values,
        )
    return grads


def make_guided_denoise_fn(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: PreferenceScorer,
    guidance_weight: float,
    num_scored_steps: int,
    max_guidance_norm: float | None = None,
    stats: GuidanceStats | None = None,
    gradient_fn: GradientFn | None = None,
) -> Callable[[Tensor, Tensor], Tensor]:
    """The `denoise_fn(x_t, t) → v'` that `euler_integrate` calls once per flow step."""
    if guidance_weight == 0.0:
        return lambda x_t, t: backbone.velocity(encoded, x_t, t)

    k, a = num_scored_steps, backbone.action_dim
    # The scorer's view of the state does not change across flow steps: project it (and, for our scorer, its
    # attention keys/values) once per chunk; each flow step then only runs the K action queries.
    with torch.inference_mode(False), torch.no_grad():
        context = scorer.project_context(encoded.tokens.clone())
        precompute = getattr(scorer, "precompute_keys_values", None)
        keys_values = precompute(context) if precompute is not None else None
        mask = encoded.mask.clone()  # cloned here, outside inference mode, so no flow step has to clone it

    def guided_velocity(x_t: Tensor, t: Tensor) -> Tensor:
        v = backbone.velocity(encoded, x_t, t)  # (B, H, padded_A), frozen
        clean = x_t - t[:, None, None] * v  # â0
        grads = preference_gradient(scorer, context, mask, clean[:, :k, :a], keys_values, gradient_fn)  # (B, K, A)
        step = guidance_weight * grads
        finite = torch.isfinite(step).flatten(1).all(dim=1)
        step = torch.where(finite[:, None, None], step, torch.zeros_like(step))
        norms = step.flatten(1).norm(dim=1)
        if max_guidance_norm is not None:
            scale = (max_guidance_norm / norms.clamp_min(1e-12)).clamp(max=1.0)
            step = step * scale[:, None, None]
        if stats is not None:
            stats.non_finite_steps += int((~finite).sum())
            if max_guidance_norm is not None:
                stats.clipped_steps += int((norms > max_guidance_norm).sum())
            stats.grad_norms.append(torch.where(finite, grads.flatten(1).norm(dim=1), torch.nan).detach().cpu())
        guided = v.clone()
        guided[:, :k, :a] = v[:, :k, :a] - step.to(v.dtype)
        return guided

    return guided_velocity


def sample_guided_chunk(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: PreferenceScorer,
    guidance_weight: float,
    num_scored_steps: int,
    noise: Tensor | None = None,
    num_steps: int | None = None,
    max_guidance_norm: float | None = None,
    stats: GuidanceStats | None = None,
    gradient_fn: GradientFn | None = None,
) -> Tensor:
    """Sample one chunk per observation, (B, H, padded_A), in normalised action coordinates."""
    if noise is None:
        noise = backbone.sample_noise(encoded.batch_size, encoded.tokens.device)
    denoise_fn = make_guided_denoise_fn(
        backbone, encoded, scorer, guidance_weight, num_scored_steps, max_guidance_norm, stats, gradient_fn
    )
    with torch.no_grad():
        return euler_integrate(denoise_fn, noise, num_steps or backbone.num_inference_steps)


def rerank_chunks(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: PreferenceScorer,
    num_candidates: int,
    num_scored_steps: int,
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
        scores = scorer(context, repeated.mask, candidates[:, :num_scored_steps, : backbone.action_dim])
    scores = scores.view(b, num_candidates)
    best = scores.argmax(dim=1)
    chunks = candidates.view(b, num_candidates, *candidates.shape[1:])[torch.arange(b), best]
    return chunks, scores
