"""Episode runners: a policy drives the insertion env, one episode at a time or several in lockstep.

:func:`run_takeover_episode` runs one episode in which the takeover gate (:mod:`lerobot_prefflow.rollout.gate`) may
hand control to the scripted expert, as ``lerobot-rollout --strategy.type=dagger`` hands it to a human; with
``max_takeovers=0`` it is a plain rollout. :func:`run_episode_wave` steps several episodes together with one batched
policy call per chunk (what ``lerobot-eval --eval.batch_size=N`` does with a vector env); an episode's flow noise is
drawn from its own seed, so that a batched run reproduces one-at-a-time episodes (up to floating-point batching
effects). Episodes of a wave start together, so their chunk boundaries line up, and an episode that ends leaves the
batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from lerobot_prefflow.rollout.gate import CORRECTION_EXPERT_PARAMS, GateConfig, TakeoverGate
from lerobot_prefflow.sim.expert import ExpertParams, ScriptedExpert, expert_seed

if TYPE_CHECKING:
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter


class Policy(Protocol):
    """What the recorder drives: ``reset()`` at episode start and after each handback, ``act(obs) -> (4,)``."""

    def reset(self) -> None: ...

    def act(self, obs: dict, task: str) -> np.ndarray: ...


@dataclass
class EpisodeStats:
    seed: int
    success: bool
    steps: int
    takeovers: int
    takeover_steps: int
    takeover_seconds: float
    reasons: list[str] = field(default_factory=list)
    segments: list[tuple[int, int]] = field(default_factory=list)  # [start, end) frame indices


def run_takeover_episode(env, policy: Policy, seed: int, gate_cfg: GateConfig | None = None,
                         expert_params: ExpertParams | None = None, on_frame=None) -> EpisodeStats:
    """One episode: ``policy`` drives, the gate hands over to the expert. ``on_frame(obs, action, intervention)``
    gets the observation *before* each step and the action the env actually applied on it."""
    base = env.unwrapped
    spec = base.spec_task
    cfg = gate_cfg or GateConfig()
    fps = base.metadata["render_fps"]
    obs, info = env.reset(seed=seed)
    policy.reset()
    if hasattr(policy, "seed"):  # a sampling policy draws its noise from the episode's seed: reruns are identical
        policy.seed(seed)
    gate = TakeoverGate(spec, cfg)
    expert = ScriptedExpert(spec, seed=expert_seed(seed), params=expert_params or CORRECTION_EXPERT_PARAMS, fps=fps)
    human, pending, pending_reason, seg_start, last_end = False, None, None, 0, -10**9
    reasons, segments = [], []
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        state = base.privileged_state()
        gate.observe(state)
        if not human:
            if (pending is None and len(segments) < cfg.max_takeovers and steps - last_end >= cfg.cooldown):
                reason = gate.check(state, steps)
                if reason is not None:
                    pending, pending_reason = steps + cfg.reaction_delay, reason
            if pending is not None and steps >= pending:
                human, seg_start, pending = True, steps, None
                reasons.append(pending_reason)
                expert.takeover(state)
        action = expert.act(state) if human else policy.act(obs, base.task_description)
        prev_obs = obs
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if on_frame is not None:
            on_frame(prev_obs, base.target.astype(np.float32), human)
        if human:
            seg_len = steps - seg_start
            st = base.privileged_state()
            engaged = st["insertion_depth"] >= cfg.handback_depth and st["misalignment"] <= spec.clearance + 3e-4
            if (seg_len >= cfg.min_segment and engaged) or seg_len >= cfg.max_segment or terminated or truncated:
                segments.append((seg_start, steps))
                human, last_end = False, steps
                if not (terminated or truncated):
                    policy.reset()
                    gate.reset()
    to_steps = sum(e - s for s, e in segments)
    return EpisodeStats(seed=seed, success=bool(info["is_success"]), steps=steps, takeovers=len(segments),
                        takeover_steps=to_steps, takeover_seconds=to_steps / fps, reasons=reasons, segments=segments)


def summarize(stats: Sequence[EpisodeStats]) -> dict:
    n = len(stats)
    with_to = [s for s in stats if s.takeovers > 0]
    return {
        "episodes": n,
        "success_rate": float(np.mean([s.success for s in stats])) if n else 0.0,
        "episodes_with_takeover": len(with_to),
        "takeovers_per_episode": float(np.mean([s.takeovers for s in stats])) if n else 0.0,
        "takeover_seconds_per_episode": float(np.mean([s.takeover_seconds for s in stats])) if n else 0.0,
        "takeover_seconds_per_takeover_episode": (
            float(np.mean([s.takeover_seconds for s in with_to])) if with_to else 0.0
        ),
        "reasons": {r: sum(s.reasons.count(r) for s in stats) for r in ("misaligned", "jammed", "drift")},
    }


def run_episode_wave(envs: list, policy: LeRobotPolicyAdapter, seeds: list[int],
                     on_action: Callable[[int, np.ndarray], None] | None = None) -> list[EpisodeStats]:
    """One wave: `envs[i]` runs episode `seeds[i]` until it terminates or is truncated.

    `on_action(seed, action)` sees every action sent to an env (for tests and logging).
    """
    import torch

    if len(seeds) > len(envs):
        raise ValueError(f"a wave of {len(seeds)} episodes needs as many envs; got {len(envs)}")
    observations = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds, strict=False)]
    generators = [torch.Generator().manual_seed(seed) for seed in seeds]  # as LeRobotPolicyAdapter.seed does
    task = envs[0].unwrapped.task_description
    active = list(range(len(seeds)))
    results: dict[int, EpisodeStats] = {}
    step, chunk = 0, None
    while active:
        if chunk is None or step % chunk.shape[1] == 0:
            chunk = policy.act_chunks([observations[i] for i in active], task, [generators[i] for i in active])
            rows = {i: row for row, i in enumerate(active)}
        still_active = []
        for i in active:
            action = chunk[rows[i], step % chunk.shape[1]]
            if on_action is not None:
                on_action(seeds[i], action)
            observations[i], _, terminated, truncated, info = envs[i].step(action)
            if terminated or truncated:
                results[i] = EpisodeStats(seed=seeds[i], success=bool(info["is_success"]), steps=step + 1,
                                          takeovers=0, takeover_steps=0, takeover_seconds=0.0)
            else:
                still_active.append(i)
        active = still_active  # an episode that ended leaves the batch at the next chunk
        step += 1
    return [results[i] for i in range(len(seeds))]

