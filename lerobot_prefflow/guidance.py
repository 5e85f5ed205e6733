"""Preference-guided flow sampling: QGF's update with the preference gradient (paper Eq. "guided-sampler").

In pi05's convention t runs from 1 (noise) to 0 (action), x_t = t·noise + (1 − t)·a and dt = −1/T, so at flow
step i (t = t_i = 1 − i/T):

    â0  = x_t − t·v                           one-Euler-step estimate of the clean chunk
    v'  = v − λ·w_i·∇_a F(s, â0[:, :K, :A])    minus, because dt < 0 moves x along −v

w_i comes from the schedule (`guidance_schedule.py`; the paper's is w_i = 1). Every backbone arrives here in that
time (NOISE_AT_1, LeRobot's `euler_integrate`'s): `backbones.registry.make_backbone` adapts a NOISE_AT_0 one once,
time-reversed (`backbones.protocol.as_noise_at_1`). Only the real action dims receive guidance, and by default
only the first K steps.

One contract (as diffusers' schedulers state `step()`): a `Correction` maps the base's velocity at flow step i to
the sampled one, `correct(x_t, t, v, step_index) → v'`, and may move the finished chunk (`finish`); `sample_chunk`
runs `euler_integrate` with the step index and a correction. One unit per update kind, all through
`apply_guidance`: `NoCorrection` (the base; λ = 0), `CleanEstimateGuidance` (∇F at â0, v held constant: QGF, the
paper; `guide_velocity`, eager or compiled), `ThroughVelocityGuidance` (∇ of F(â0(x_t)) through the frozen
velocity field, DPS-style, on every chunk step) and `PosthocStep` (a ← a + λ·∇F(a) after the flow). λ·w_i = 0
leaves v untouched: the sampler is then bit-identical to the base's.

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
from typing import Protocol

import torch
from torch import Tensor

from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.rtc.modeling_rtc import RTCProcessor

from .backbones.protocol import NOISE_AT_1, EncodedObservation, FlowBackbone, clean_estimate
from .guidance_schedule import GuidanceSchedule
from .scoring import KeysValues, Scorer, score_and_gradient


@dataclass(frozen=True)
class Guidance:
    """How a chunk is guided (the policy builds it from `PrefflowConfig.guidance`, a `GuidanceConfig`)."""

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


def apply_guidance(x: Tensor, grads: Tensor, window: slice, action_dim: int, weight: float | Tensor,
                   max_norm: float | Tensor | None = None, normalize: bool = False,
                   sign: float = -1.0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """x + sign·(λ·∇F, made safe by `guidance_step`) on chunk steps `window` and the real dims: the one update
    every kind of guidance makes. sign −1 for a velocity (the flow follows it along dt < 0), +1 for an action.

    Returns x' (the shape of x), ‖∇F‖ per sample (NaN where not finite), finite (B,) and clipped (B,) flags.
    """
    step, grad_norms, finite, clipped = guidance_step(grads, weight, max_norm, normalize)
    moved = x.clone()
    moved[:, window, :action_dim] = x[:, window, :action_dim] + sign * step.to(x.dtype)
    return moved, grad_norms, finite, clipped


def guide_velocity(
    gradient: Callable[[Tensor], Tensor], x_t: Tensor, t: Tensor, v: Tensor, scored_steps: int, action_dim: int,
    weight: float | Tensor, max_norm: float | Tensor | None = None, normalize: bool = False, offset: int = 0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One flow step's clean-estimate guidance: v' = v − λ·∇F(â0), â0 = x_t − t·v, on chunk steps [o, o + K) and
    the real dims only.

    `gradient(â0[:, o:o+K, :A])` returns ∇F; v is a constant. λ is a scalar or one weight per real action dim (A,)
    (the schedule's w_i already in it). o = `offset` (0: the first K steps; see `executed_offset`). See
    `guidance_step` for the normalisation, the finite check and the cap.

    Returns:
        v' (B, H, padded_A), ‖∇F‖ per sample (NaN where not finite), finite (B,) and clipped (B,) flags.
    """
    window, a = slice(offset, offset + scored_steps), action_dim
    grads = gradient(clean_estimate(x_t[:, window, :a], t, v[:, window, :a]))
    return apply_guidance(v, grads, window, a, weight, max_norm, normalize)


class CompiledGuidance:
    """`guide_velocity` with ∇F as `torch.func.grad`, all in one `torch.compile`d graph, for `guidance.compile`.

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
                 weight: float | Tensor, max_norm: float | None, context: Tensor,
                 context_mask: Tensor, keys_values: KeysValues | None,
                 normalize: bool = False, offset: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        kv_flat = [kv for pair in keys_values for kv in pair] if keys_values is not None else []
        with torch.inference_mode(False), torch.enable_grad():
            weight = torch.as_tensor(weight, dtype=v.dtype, device=v.device)
            # No cap is a cap at infinity: the scale is then exactly 1, so the step is unchanged.
            max_norm = torch.tensor(float("inf") if max_norm is None else max_norm, device=v.device)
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
                                  t: Tensor, scored_steps: int, offset: int = 0) -> Tensor:
        """∇_{x_t} F(â0[:, o:o+K]), â0 = x_t − t·v(x_t, t), on the real dims, (B, H, A): autograd through the frozen
        velocity field (its parameters stay frozen; only x_t is differentiated)."""
        window, a = slice(offset, offset + scored_steps), backbone.action_dim
        with torch.inference_mode(False), torch.enable_grad():
            x = x_t.detach().clone().requires_grad_(True)
            t = t.detach().clone()
            v = backbone.velocity(encoded, x, t)
            clean = clean_estimate(x[:, window, :a], t, v[:, window, :a])
            score = self.scorer(self.context, self.mask, clean, keys_values=self.keys_values).sum()
            (grads,) = torch.autograd.grad(score, x)
        return grads[:, :, :a]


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


# ------------------------------------------------------------------------------------------------ corrections
class Correction(Protocol):
    """What the sampler applies at each flow step i (the index from `euler_integrate(step_aware=True)`, never
    recovered from t) and, once, to the finished chunk."""

    def correct(self, x_t: Tensor, t: Tensor, v: Tensor, step_index: int) -> Tensor: ...

    def finish(self, chunk: Tensor) -> Tensor: ...


class NoCorrection:
    """The base's own sampler: v and the chunk as they are."""

    def correct(self, x_t: Tensor, t: Tensor, v: Tensor, step_index: int) -> Tensor:
        return v

    def finish(self, chunk: Tensor) -> Tensor:
        return chunk


NO_CORRECTION = NoCorrection()


class _ScheduledGuidance(NoCorrection):
    """A guided flow step at each i with λ·w_i ≠ 0 (`_guide`); the others keep v and record NaN in `stats`."""

    def __init__(self, view: ScorerView, guidance: Guidance, weights: list[float | Tensor], action_dim: int,
                 stats: GuidanceStats | None, offset: int):
        self.view, self.guidance, self.weights, self.action_dim = view, guidance, weights, action_dim
        self.stats, self.offset = stats, offset

    def correct(self, x_t: Tensor, t: Tensor, v: Tensor, step_index: int) -> Tensor:
        weight = self.weights[step_index]
        if not isinstance(weight, Tensor) and weight == 0.0:
            if self.stats is not None:
                self.stats.grad_norms.append(torch.full((x_t.shape[0],), torch.nan))
            return v
        guided, grad_norms, finite, clipped = self._guide(x_t, t, v, weight)
        _record(self.stats, grad_norms, finite, clipped, self.guidance.max_norm is not None)
        return guided

    def _guide(self, x_t: Tensor, t: Tensor, v: Tensor, weight) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        raise NotImplementedError


class CleanEstimateGuidance(_ScheduledGuidance):
    """v' = v − λ·w_i·∇F(â0) on the scored window (`guide_velocity`); `compiled` runs it as one graph."""

    def __init__(self, *args, compiled: CompiledGuidance | None = None):
        super().__init__(*args)
        self.compiled = compiled

    def _guide(self, x_t, t, v, weight):
        g, k, view = self.guidance, self.guidance.scored_steps, self.view
        if self.compiled is not None:
            return self.compiled(x_t, t, v, k, self.action_dim, weight, g.max_norm, view.context, view.mask,
                                 view.keys_values, g.normalize, self.offset)
        return guide_velocity(view.gradient, x_t, t, v, k, self.action_dim, weight, g.max_norm, g.normalize,
                              self.offset)


class ThroughVelocityGuidance(_ScheduledGuidance):
    """v' = v − λ·w_i·∇_{x_t}F(â0(x_t)) on every chunk step: ∇ through the frozen velocity field (DPS-style), which
    takes a velocity pass of its own under autograd (the sampler's v carries no graph)."""

    def __init__(self, *args, backbone: FlowBackbone, encoded: EncodedObservation):
        super().__init__(*args)
        self.backbone, self.encoded = backbone, encoded

    def _guide(self, x_t, t, v, weight):
        g = self.guidance
        grads = self.view.gradient_through_velocity(self.backbone, self.encoded, x_t, t, g.scored_steps, self.offset)
        return apply_guidance(v, grads, slice(None), self.action_dim, weight, g.max_norm, g.normalize)


class PosthocStep(NoCorrection):
    """No guidance during the flow; then the finished chunk moves once, a ← a + λ·∇F(a) on steps [o, o + K).

    This is what one-flow-step guidance amounts to (at T = 1, â0 + λ·∇F(â0)), as a step of its own after any
    sampler (and after RTC's flow). The sign is +: here the action itself moves, not a velocity.
    """

    def __init__(self, view: ScorerView, guidance: Guidance, action_dim: int, stats: GuidanceStats | None,
                 offset: int):
        self.view, self.guidance, self.action_dim, self.stats, self.offset = view, guidance, action_dim, stats, offset

    def finish(self, chunk: Tensor) -> Tensor:
        g, window, a = self.guidance, slice(self.offset, self.offset + self.guidance.scored_steps), self.action_dim
        weight = _dims_weight(g.weight, g, a, chunk.device)
        moved, grad_norms, finite, clipped = apply_guidance(chunk, self.view.gradient(chunk[:, window, :a]), window,
                                                            a, weight, g.max_norm, g.normalize, sign=1.0)
        _record(self.stats, grad_norms, finite, clipped, g.max_norm is not None)
        return moved


def guidance_correction(
    backbone: FlowBackbone,
    encoded: EncodedObservation,
    scorer: Scorer,
    guidance: Guidance,
    num_steps: int,
    stats: GuidanceStats | None = None,
    compiled: CompiledGuidance | None = None,
    view: ScorerView | None = None,
    offset: int = 0,
) -> Correction:
    """The `Correction` that `guidance` asks for on a `num_steps` sampler (the schedule is checked against it).

    `view` fixes what the scorer reads (default: `encoded`); `compiled` (a `CompiledGuidance` of this scorer)
    runs each clean-estimate step as one graph; `offset` o: the scored window is chunk steps [o, o + K) (see the
    module docstring for RTC).
    """
    a, device = backbone.action_dim, encoded.tokens.device
    weights = [_dims_weight(guidance.weight * w, guidance, a, device) for w in guidance.schedule.weights(num_steps)]
    if guidance.active and guidance.schedule.posthoc:
        return PosthocStep(view or ScorerView(scorer, encoded), guidance, a, stats, offset)
    if not any(isinstance(w, Tensor) or w != 0.0 for w in weights):
        return NO_CORRECTION  # λ = 0, or a schedule that guides no step: pi05's own sampler, bit for bit
    args = (view or ScorerView(scorer, encoded), guidance, weights, a, stats, offset)
    if guidance.through_velocity:
        return ThroughVelocityGuidance(*args, backbone=backbone, encoded=encoded)
    return CleanEstimateGuidance(*args, compiled=compiled)


def corrected_denoise_fn(backbone: FlowBackbone, encoded: EncodedObservation,
                         correction: Correction) -> Callable[[Tensor, Tensor, int], Tensor]:
    """The `denoise_fn(x_t, t, step_index) → v'` that `euler_integrate(..., step_aware=True)` calls per flow step."""
    if backbone.time_convention != NOISE_AT_1:
        raise ValueError(f"prefflow samples in LeRobot's `euler_integrate` time ({NOISE_AT_1}), but this backbone "
                         f"runs in {backbone.time_convention!r}: build it with `backbones.registry.make_backbone`, "
                         "or wrap it with `backbones.protocol.as_noise_at_1`.")
    return lambda x_t, t, step_index: correction.correct(x_t, t, backbone.velocity(encoded, x_t, t), step_index)


def make_guided_denoise_fn(backbone: FlowBackbone, encoded: EncodedObservation, scorer: Scorer, guidance: Guidance,
                           num_steps: int, **kwargs) -> Callable[[Tensor, Tensor, int], Tensor]:
    """`corrected_denoise_fn` of `guidance_correction(...)` (same arguments): guided sampling in your own loop."""
    return corrected_denoise_fn(backbone, encoded, guidance_correction(backbone, encoded, scorer, guidance,
                                                                       num_steps, **kwargs))


def sample_chunk(backbone: FlowBackbone, encoded: EncodedObservation, correction: Correction = NO_CORRECTION,
                 noise: Tensor | None = None, num_steps: int | None = None, rtc: RTCInputs = NO_RTC,
                 rtc_repeat: int = 1) -> Tensor:
    """One chunk per observation, (B, H, padded_A), normalised: LeRobot's `euler_integrate` over the base's
    velocity, corrected at each flow step, then `correction.finish`. `rtc` goes to `euler_integrate` as is, so RTC
    wraps the corrected velocity (module docstring); `rtc_repeat`: see `RTCInputs.integrate_kwargs`."""
    if noise is None:
        noise = backbone.sample_noise(encoded.batch_size, encoded.tokens.device)
    with torch.no_grad():
        chunk = euler_integrate(corrected_denoise_fn(backbone, encoded, correction), noise,
                                num_steps or backbone.num_inference_steps, step_aware=True,
                                **rtc.integrate_kwargs(repeat=rtc_repeat))
    return correction.finish(chunk)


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
    """Sample one chunk per observation, (B, H, padded_A), in normalised action coordinates, guided by `guidance`.

    The scorer reads `scorer_encoded`'s conditioning when given (the shuffled-context control), else `encoded`'s;
    the base always samples from `encoded`. `offset` o places the scored window at [o, o + K) (the policy passes
    `executed_offset(inference_delay)`).
    """
    num_steps = num_steps or backbone.num_inference_steps
    if stats is not None:
        stats.scored_offset = offset
    view = ScorerView(scorer, scorer_encoded if scorer_encoded is not None else encoded) if guidance.active else None
    correction = guidance_correction(backbone, encoded, scorer, guidance, num_steps, stats, compiled, view, offset)
    return sample_chunk(backbone, encoded, correction, noise, num_steps, rtc)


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
    b = encoded.batch_size
    repeated = backbone.repeat(encoded, num_candidates)
    candidates = sample_chunk(backbone, repeated, NO_CORRECTION, noise, num_steps, rtc, rtc_repeat=num_candidates)
    with torch.no_grad():
        context = scorer.project_context(repeated.tokens)
        scores = scorer(context, repeated.mask,
                        candidates[:, offset:offset + scored_steps, : backbone.action_dim])
    scores = scores.view(b, num_candidates)
    best = scores.argmax(dim=1)
    chunks = candidates.view(b, num_candidates, *candidates.shape[1:])[torch.arange(b), best]
    return chunks, scores
