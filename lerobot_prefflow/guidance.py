"""Preference-guided flow sampling: QGF's update with the preference gradient (paper Eq. "guided-sampler").

In pi05's convention t runs from 1 (noise) to 0 (action), x_t = t·noise + (1 − t)·a and dt = −1/T, so at flow
step i (t = t_i = 1 − i/T):

    â0  = x_t − t·v                           one-Euler-step estimate of the clean chunk
    v'  = v − λ·w_i·∇_a F(s, â0[:, :K, :A])    minus, because dt < 0 moves x along −v

w_i comes from the schedule (`guidance_schedule.py`; the paper's is w_i = 1). v is treated as a constant (no
gradient through the frozen velocity field: QGF's identity-Jacobian choice) unless `Guidance.through_velocity`
asks for the gradient of F(â0(x_t)) w.r.t. x_t through v (DPS-style; the step then covers every chunk step).
That is the NOISE_AT_1 convention of pi05, pi0 and SmolVLA; `guide_velocity` also has the NOISE_AT_0 form
(â0 = x_t + (1 − t)·v, v' = v + λ·∇F), and a NOISE_AT_0 backbone is sampled time-reversed
(`backbones.protocol.as_noise_at_1`), since LeRobot's `euler_integrate` runs t from 1 to 0. Only the real action
dims receive guidance, and by default only the first K steps; λ = 0 (or w_i = 0) returns v untouched, so the
sampler is then bit-identical to the base's. The loop itself is LeRobot's `euler_integrate`; this
module only supplies its `denoise_fn`, plus the `posthoc` step on the finished chunk.

Real-time chunking (RTC, `lerobot-rollout --inference.type=rtc`). `euler_integrate` wraps the `denoise_fn` in
`RTCProcessor.denoise_step`, so with RTC each flow step's velocity is

    v'' = v' − w_rtc(t)·(prev − (x_t − t·v'))·W        W: RTC's prefix weights (1 on [0, d), fading to 0 at h)

— RTC corrects the *guided* velocity v' toward the previous chunk's leftover `prev` on the chunk's prefix (d =
`inference_delay`, h = `execution_horizon`). Guidance, for its part, scores the window of actions that will actually
be executed: steps [o, o + K) with o = d (`executed_offset`), because the RTC queue drops the first d actions of a
new chunk (they were executed from the old chunk while this one was computed). Guidance and RTC therefore never
pull on the same dropped steps: [0, d) belongs to RTC alone (pinned to `prev`, then discarded), and on [d, h) both
act, RTC's pull fading out as guidance's window begins. A scorer trained with `prefflow-pairs --scored_offset=d`
(human actions s+d … s+d+K−1 against base steps [d, d+K) sampled at frame s) matches that window. Without RTC
(sync inference, or λ with no `inference_delay`) o = 0: the first K steps, the paper's window.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.rtc.modeling_rtc import RTCProcessor

from .backbones.protocol import (
    NOISE_AT_1,
    EncodedObservation,
    FlowBackbone,
    as_noise_at_1,
    clean_estimate,
    noise_level,
    velocity_sign,
)
from .guidance_schedule import GuidanceSchedule, step_index
from .scoring import KeysValues, Scorer, score_and_gradient


@dataclass(frozen=True)
class Guidance:
    """How a chunk is guided (the policy builds it from `PrefflowConfig`'s fields of the same meaning)."""

    weight: float  # λ ≥ 0
    scored_steps: int  # K
    schedule: GuidanceSchedule = field(default_factory=GuidanceSchedule)
    max_norm: float | None = None  # cap on each sample's ‖λ·w_i·∇F‖ per flow step
    normalize: bool = False  # follow ∇F/‖∇F‖: λ is then the step's length in normalised action units
    dims: tuple[int, ...] | None = None  # the guided real action dims (None: all)
    through_velocity: bool = False  # ∇ of F(â0(x_t)) w.r.t. x_t through the frozen velocity field (DPS)

    @property
    def active(self) -> bool:
        return self.weight != 0.0


@dataclass
class GuidanceStats:
    """What happened during one guided chunk, for logging and plots."""

    grad_norms: list[Tensor] = field(default_factory=list)  # per flow step, (B,)
    non_finite_steps: int = 0  # (sample, step) pairs left unguided because ∇F was not finite
    clipped_steps: int = 0  # (sample, step) pairs whose guidance norm was capped
    scored_offset: int = 0  # o: the chunk steps [o, o + K) that were scored (the RTC delay; 0 without RTC)


@dataclass(frozen=True)
class RTCInputs:
    """LeRobot's real-time-chunking arguments for one chunk, handed verbatim to `euler_integrate`.

    `prev_chunk_left_over` is (T_prev, A) or (B, T_prev, A) in normalised action units (the unexecuted tail of the
    previous chunk, as `lerobot-rollout`'s RTC queue keeps it); None on the first chunk (RTC then changes nothing).
    """

    processor: RTCProcessor | None = None
    enabled: bool = False
    inference_delay: int | None = None
    prev_chunk_left_over: Tensor | None = None
    execution_horizon: int | None = None

    def integrate_kwargs(self, repeat: int = 1) -> dict:
        """The keyword arguments of `euler_integrate`; `repeat` > 1 repeats a batched leftover for rerank's
        candidates (row i → rows i·n … i·n+n−1, as `FlowBackbone.repeat` orders them)."""
        prev = self.prev_chunk_left_over
        if prev is not None and repeat > 1 and prev.dim() == 3 and prev.shape[0] > 1:
            prev = prev.repeat_interleave(repeat, 0)
        return {"rtc_processor": self.processor, "rtc_enabled": self.enabled and self.processor is not None,
                "inference_delay": self.inference_delay, "prev_chunk_left_over": prev,
                "execution_horizon": self.execution_horizon}


NO_RTC = RTCInputs()


def executed_offset(inference_delay: int | None, chunk_size: int, scored_steps: int) -> int:
    """o: the first chunk step that will be executed, where guidance's K-step window starts.

    LeRobot's RTC queue drops the first `inference_delay` actions of a new chunk (`ActionQueue.merge`), so those
    are never executed; sync inference (no delay) executes from step 0. Clamped so that the window [o, o + K) fits
    in the chunk.
    """
    return max(0, min(int(inference_delay or 0), chunk_size - scored_steps))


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


def guidance_step(grads: Tensor, weight: float | Tensor, max_norm: float | Tensor | None = None,
                  normalize: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """λ·∇F per sample, made safe: (normalised,) weighted, non-finite samples zeroed, then capped.

    `weight` is a scalar or one weight per action dim (the last axis of `grads`). Returns the step (shape of
    `grads`), ‖∇F‖ per sample (NaN where not finite) and the finite and clipped flags, (B,) each.
    """
    norms = grads.flatten(1).norm(dim=1)
    direction = grads / norms.clamp_min(1e-12)[:, None, None] if normalize else grads
    step = weight * direction
    finite = torch.isfinite(step).flatten(1).all(dim=1)
    step = torch.where(finite[:, None, None], step, torch.zeros_like(step))
    clipped = torch.zeros_like(finite)
    if max_norm is not None:
        step_norms = step.flatten(1).norm(dim=1)
        clipped = step_norms > max_norm
        step = step * (max_norm / step_norms.clamp_min(1e-12)).clamp(max=1.0)[:, None, None]
    return step, torch.where(finite, norms, torch.nan), finite, clipped


def guide_velocity(
    gradient: Callable[[Tensor], Tensor], x_t: Tensor, t: Tensor, v: Tensor, scored_steps: int, action_dim: int,
    guidance_weight: float | Tensor, max_guidance_norm: float | Tensor | None = None, normalize: bool = False,
    offset: int = 0, convention: str = NOISE_AT_1,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One flow step's guidance: v' = v − λ·∇F(â0), â0 = x_t − t·v, on chunk steps [o, o + K) and real dims only.

    That is the NOISE_AT_1 form; in general â0 = x_t − σ·s·v and v' = v − s·λ·∇F(â0) (`convention`, see
    `backbones/protocol.py`): for NOISE_AT_0, â0 = x_t + (1 − t)·v and v' = v + λ·∇F.

    `gradient(â0[:, o:o+K, :A])` returns ∇F; v is a constant. λ is a scalar or one weight per real action dim (A,)
    (the schedule's w_i already in it). o = `offset` (0: the first K steps; see `executed_offset`). See
    `guidance_step` for the normalisation, the finite check and the cap.

    Returns:
        v' (B, H, padded_A), ‖∇F‖ per sample (NaN where not finite), finite (B,) and clipped (B,) flags.
    """
    window, a = slice(offset, offset + scored_steps), action_dim
    clean = clean_estimate(x_t[:, window, :a], t, v[:, window, :a], convention)
    step, grad_norms, finite, clipped = guidance_step(gradient(clean), guidance_weight, max_guidance_norm, normalize)
    guided = v.clone()
    guided[:, window, :a] = v[:, window, :a] - velocity_sign(convention) * step.to(v.dtype)
    return guided, grad_norms, finite, clipped


class CompiledGuidance:
    """`guide_velocity` with ∇F as `torch.func.grad`, all in one `torch.compile`d graph, for `compile_guidance`.

    On CPU, eager guidance runs the scorer's ~25 small ops, their backward and ~15 ops around them one by one, and
    that dispatch overhead, not arithmetic, is its cost (docs/benchmarks.md). One graph fuses all of it. λ and the
    norm cap enter as tensors, so changing them does not recompile; the first call per input shape compiles
    (about 20 s on 2 CPU cores; needs a C++ compiler), and so does each new window offset (RTC's delay, a small
    integer: a few compiles per session). Matches eager autograd to float precision (tests/test_guidance.py).
    """

    def __init__(self, scorer: Scorer):
        from torch.func import grad

        def total_score(actions: Tensor, context: Tensor, context_mask: Tensor, *kv_flat: Tensor) -> Tensor:
            keys_values = list(zip(kv_flat[0::2], kv_flat[1::2])) if kv_flat else None
            return scorer(context, context_mask, actions, keys_values=keys_values).sum()

        score_gradient = grad(total_score)

        def step(x_t, t, v, weight, max_norm, k: int, a: int, normalize: bool, offset: int, context, context_mask,
                 *kv_flat):
            return guide_velocity(lambda clean: score_gradient(clean, context, context_mask, *kv_flat),
                                  x_t, t, v, k, a, weight, max_norm, normalize, offset)

        self._step = torch.compile(step, dynamic=False, fullgraph=True)

    def __call__(self, x_t: Tensor, t: Tensor, v: Tensor, scored_steps: int, action_dim: int,
                 guidance_weight: float | Tensor, max_guidance_norm: float | None, context: Tensor,
                 context_mask: Tensor, keys_values: KeysValues | None,
                 normalize: bool = False, offset: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        kv_flat = [kv for pair in keys_values for kv in pair] if keys_values is not None else []
        with torch.inference_mode(False), torch.enable_grad():
            weight = torch.as_tensor(guidance_weight, dtype=v.dtype, device=v.device)
            # No cap is a cap at infinity: the scale is then exactly 1, so the step is unchanged.
            max_norm = torch.tensor(float("inf") if max_guidance_norm is None else max_guidance_norm,
                                    device=v.device)
            return self._step(x_t, t, v, weight, max_norm, scored_steps, action_dim, normalize, offset, context,
                              context_mask, *kv_flat)


class ScorerView:
    """The scorer with one chunk's state fixed: its context (and, for our scorer, attention keys/values) are
    state-only, so they are computed once per chunk and each flow step only runs the K action queries."""

    def __init__(self, scorer: Scorer, encoded: EncodedObservation):
        self.scorer = scorer
        with torch.inference_mode(False), torch.no_grad():
            self.context = scorer.project_context(encoded.tokens.clone())
            self.keys_values = scorer.precompute_keys_values(self.context)
            self.mask = encoded.mask.clone()  # cloned here, outside inference mode, so no step has to clone it

    def gradient(self, actions: Tensor) -> Tensor:
        """∇_a F(s, a) for actions (B, K, A)."""
        return preference_gradient(self.scorer, self.context, self.mask, actions, self.keys_values)

    def gradient_through_velocity(self, backbone: FlowBackbone, encoded: EncodedObservation, x_t: Tensor,
                                  t: Tensor, scored_steps: int, offset: int = 0) -> tuple[Tensor, Tensor]:
        """v(x_t, t) and ∇_{x_t} F(â0[:, o:o+K]), â0 = x_t − t·v(x_t, t), on the real dims, (B, H, A): autograd
        through the frozen velocity field (its parameters stay frozen; only x_t is differentiated)."""
        window, a = slice(offset, offset + scored_steps), backbone.action_dim
        with torch.inference_mode(False), torch.enable_grad():
            x = x_t.detach().clone().requires_grad_(True)
            t = t.detach().clone()
            v = backbone.velocity(encoded, x, t)
            clean = clean_estimate(x[:, window, :a], t, v[:, window, :a], backbone.time_convention)
            score = self.scorer(self.context, self.mask, clean, keys_values=self.keys_values).sum()
            (grads,) = torch.autograd.grad(score, x)
        return v.detach(), grads[:, :, :a]


def _record(stats: GuidanceStats | None, grad_norms: Tensor, finite: Tensor, clipped: Tensor, capped: bool) -> None:
    if stats is None:
        return
    stats.non_finite_steps += int((~finite).sum())
    if capped:
        stats.clipped_steps += int(clipped.sum())
    stats.grad_norms.append(grad_norms.detach().cpu())


def _dims_weight(value: float, guidance: Guidance, action_dim: int, device) -> float | Tensor:
    """A weight as a scalar, or as a per-dim vector (0 off `guidance.dims`) when only some dims are guided."""
    if value == 0.0 or guidance.dims is None:
        return value
    weight = torch.zeros(action_dim, device=device)
    weight[list(guidance.dims)] = value
    return weight


def make_guided_denoise_fn(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: Scorer,
    guidance: Guidance,
    num_steps: int,
    stats: GuidanceStats | None = None,
    compiled: CompiledGuidance | None = None,
    view: ScorerView | None = None,
    offset: int = 0,
) -> Callable[[Tensor, Tensor], Tensor]:
    """The `denoise_fn(x_t, t) → v'` that `euler_integrate` calls once per flow step of a `num_steps` sampler.

    Steps whose weight λ·w_i is 0 return the base's v untouched (and record NaN in `stats`). `compiled` (a
    `CompiledGuidance` of this scorer) runs each clean-estimate step as one compiled graph. `offset` o: the scored
    window is chunk steps [o, o + K) (see the module docstring for RTC).
    """
    backbone = as_noise_at_1(backbone)  # the time of LeRobot's `euler_integrate`, which calls this denoise_fn
    plain = lambda x_t, t: backbone.velocity(encoded, x_t, t)  # noqa: E731
    device = encoded.tokens.device
    weights = [_dims_weight(guidance.weight * w, guidance, backbone.action_dim, device)
               for w in guidance.schedule.weights(num_steps)]
    if not any(isinstance(w, Tensor) or w != 0.0 for w in weights):
        return plain  # λ = 0, or a schedule without flow steps (posthoc): pi05's own sampler, bit for bit

    k, a = guidance.scored_steps, backbone.action_dim
    view = view or ScorerView(scorer, encoded)
    capped = guidance.max_norm is not None

    def guided_velocity(x_t: Tensor, t: Tensor) -> Tensor:
        weight = weights[step_index(float(noise_level(t.flatten()[:1], backbone.time_convention)), num_steps)]
        if not isinstance(weight, Tensor) and weight == 0.0:
            if stats is not None:
                stats.grad_norms.append(torch.full((x_t.shape[0],), torch.nan))
            return plain(x_t, t)
        if guidance.through_velocity:
            v, grads = view.gradient_through_velocity(backbone, encoded, x_t, t, k, offset)
            step, grad_norms, finite, clipped = guidance_step(grads, weight, guidance.max_norm, guidance.normalize)
            guided = v.clone()
            guided[:, :, :a] = v[:, :, :a] - velocity_sign(backbone.time_convention) * step.to(v.dtype)
        else:
            v = plain(x_t, t)  # (B, H, padded_A), frozen
            if compiled is not None:
                guided, grad_norms, finite, clipped = compiled(x_t, t, v, k, a, weight, guidance.max_norm,
                                                               view.context, view.mask, view.keys_values,
                                                               guidance.normalize, offset)
            else:
                guided, grad_norms, finite, clipped = guide_velocity(view.gradient, x_t, t, v, k, a, weight,
                                                                     guidance.max_norm, guidance.normalize, offset,
                                                                     backbone.time_convention)
        _record(stats, grad_norms, finite, clipped, capped)
        return guided

    return guided_velocity


def posthoc_step(view: ScorerView, chunk: Tensor, guidance: Guidance, action_dim: int,
                 stats: GuidanceStats | None = None, offset: int = 0) -> Tensor:
    """The finished chunk moved once along the preference gradient: a ← a + λ·∇F(a) on steps [o, o + K).

    This is what one-flow-step guidance amounts to (at T = 1, â0 + λ·∇F(â0)), as a step of its own after any
    sampler. The sign is +: here the action itself moves, not the velocity of a flow running toward t = 0.
    """
    window = slice(offset, offset + guidance.scored_steps)
    weight = _dims_weight(guidance.weight, guidance, action_dim, chunk.device)
    step, grad_norms, finite, clipped = guidance_step(view.gradient(chunk[:, window, :action_dim]), weight,
                                                      guidance.max_norm, guidance.normalize)
    _record(stats, grad_norms, finite, clipped, guidance.max_norm is not None)
    moved = chunk.clone()
    moved[:, window, :action_dim] = chunk[:, window, :action_dim] + step.to(chunk.dtype)
    return moved


def sample_guided_chunk(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: Scorer,
    guidance: Guidance,
    noise: Tensor | None = None,
    num_steps: int | None = None,
    stats: GuidanceStats | None = None,
    compiled: CompiledGuidance | None = None,
    rtc: RTCInputs = NO_RTC,
    offset: int = 0,
    scorer_encoded: EncodedObservation | None = None,
) -> Tensor:
    """Sample one chunk per observation, (B, H, padded_A), in normalised action coordinates.

    The scorer reads `scorer_encoded`'s conditioning when given (the shuffled-context control), else `encoded`'s;
    the base always samples from `encoded`.

    `rtc` goes to `euler_integrate` as is, so RTC wraps the guided velocity (module docstring); `offset` o places
    the scored window at [o, o + K) (the policy passes `executed_offset(inference_delay)`). A `posthoc` schedule
    moves the finished chunk after RTC's flow, on the same window.
    """
    num_steps = num_steps or backbone.num_inference_steps
    if noise is None:
        noise = backbone.sample_noise(encoded.batch_size, encoded.tokens.device)
    if stats is not None:
        stats.scored_offset = offset
    view = ScorerView(scorer, scorer_encoded if scorer_encoded is not None else encoded) if guidance.active else None
    denoise_fn = make_guided_denoise_fn(backbone, encoded, scorer, guidance, num_steps, stats, compiled, view,
                                        offset)
    with torch.no_grad():
        chunk = euler_integrate(denoise_fn, noise, num_steps, **rtc.integrate_kwargs())
    if guidance.active and guidance.schedule.posthoc:
        chunk = posthoc_step(view, chunk, guidance, backbone.action_dim, stats, offset)
    return chunk


def rerank_chunks(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: Scorer,
    num_candidates: int,
    scored_steps: int,
    noise: Tensor | None = None,
    num_steps: int | None = None,
    rtc: RTCInputs = NO_RTC,
    offset: int = 0,
) -> tuple[Tensor, Tensor]:
    """Sample N unguided candidates per observation in one batch and keep the highest-scoring one.

    With `rtc` every candidate is sampled with RTC's correction; candidates are scored on steps [o, o + K).

    Returns:
        chunks (B, H, padded_A) and all candidate scores (B, N).
    """
    b, backbone = encoded.batch_size, as_noise_at_1(backbone)
    repeated = backbone.repeat(encoded, num_candidates)
    if noise is None:
        noise = backbone.sample_noise(b * num_candidates, encoded.tokens.device)
    with torch.no_grad():
        candidates = euler_integrate(
            lambda x_t, t: backbone.velocity(repeated, x_t, t), noise, num_steps or backbone.num_inference_steps,
            **rtc.integrate_kwargs(repeat=num_candidates),
        )
        context = scorer.project_context(repeated.tokens)
        scores = scorer(context, repeated.mask,
                        candidates[:, offset:offset + scored_steps, : backbone.action_dim])
    scores = scores.view(b, num_candidates)
    best = scores.argmax(dim=1)
    chunks = candidates.view(b, num_candidates, *candidates.shape[1:])[torch.arange(b), best]
    return chunks, scores
