"""The evaluator: a policy's success rate on a seed range, one episode at a time or in batched waves.

:func:`evaluate` runs the episodes one at a time (:func:`~lerobot_prefflow.rollout.episodes.run_takeover_episode`,
the policy's own ``act``; with ``takeovers=True`` the gate and the expert stay active, for takeover statistics).
:func:`evaluate_batched` runs them ``len(envs)`` at a time with one batched policy call per chunk
(:func:`~lerobot_prefflow.rollout.episodes.run_episode_wave`) and reproduces :func:`evaluate` episode by episode up to
floating-point batching effects. Both return the same keys (:func:`evaluation_result`). :func:`evaluate_expert` is the
scripted expert's success rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict

import numpy as np

from lerobot_prefflow.rollout.episodes import EpisodeStats, Policy, run_episode_wave, run_takeover_episode, summarize
from lerobot_prefflow.rollout.gate import GateConfig
from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter
from lerobot_prefflow.sim import make_env
from lerobot_prefflow.sim.expert import run_expert_episode
from lerobot_prefflow.sim.seeds import episode_seeds


def evaluation_result(stats: Sequence[EpisodeStats], task: str, split: str) -> dict:
    """What an evaluation returns: :func:`summarize`'s statistics, the task, the split and each episode's outcome."""
    return {**summarize(stats), "task": task, "split": split, "seeds": [s.seed for s in stats],
            "successes": [s.success for s in stats]}


def evaluate(policy: Policy, task: str, n_episodes: int = 50, split: str = "deploy", purpose: str = "evaluation",
             seed_offset: int = 0, image_size: int = 64, episode_length: int | None = None,
             takeovers: bool = False, gate_cfg: GateConfig | None = None, env=None) -> dict:
    """Success rate of ``policy`` on ``n_episodes`` seeds of ``purpose`` (no recording).

    With ``takeovers=True`` the gate and expert are active (useful to measure takeover statistics only).
    """
    own_env = env is None
    env = env if env is not None else make_env(task, split, image_size, episode_length)
    gate = gate_cfg or GateConfig()
    if not takeovers:
        gate = GateConfig(**{**asdict(gate), "max_takeovers": 0})
    try:
        stats = [run_takeover_episode(env, policy, s, gate) for s in episode_seeds(purpose, n_episodes, seed_offset)]
    finally:
        if own_env:
            env.close()
    return evaluation_result(stats, task, split)


def evaluate_batched(policy: LeRobotPolicyAdapter, task: str, seeds: list[int], envs: list) -> dict:
    """Success rate of `policy` on `seeds`, `len(envs)` episodes at a time; the result has `evaluate`'s keys."""
    stats: list[EpisodeStats] = []
    for start in range(0, len(seeds), len(envs)):
        stats += run_episode_wave(envs, policy, seeds[start:start + len(envs)])
    return {**evaluation_result(stats, task, envs[0].unwrapped.split), "batch_size": len(envs)}


def evaluate_expert(task: str, n_episodes: int = 50, split: str = "deploy", purpose: str = "evaluation",
                    seed_offset: int = 0) -> dict:
    """Scripted-expert success rate (state only, no rendering)."""
    env = make_env(task, split, observation_type="agent_pos")
    try:
        res = [run_expert_episode(env, s) for s in episode_seeds(purpose, n_episodes, seed_offset)]
    finally:
        env.close()
    return {"task": task, "split": split, "episodes": n_episodes,
            "success_rate": float(np.mean([r["success"] for r in res])),
            "mean_steps": float(np.mean([r["steps"] for r in res])),
            "recoveries": int(sum(r["recoveries"] for r in res)),
            "failed_seeds": [r["seed"] for r in res if not r["success"]]}
