"""Batched evaluation: several episodes step in lockstep and share one policy call per chunk.

What `lerobot-eval --eval.batch_size=N` does with a vector env, on this project's seed ranges and with each episode's
flow noise drawn from its own seed, so that a batched run reproduces `takeovers.evaluate` episode by episode (up to
floating-point batching effects). Episodes run in waves of `batch_size`: they start together, so their chunk
boundaries line up, and an episode that ends leaves the batch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lerobot_prefflow.sim.takeovers import EpisodeStats, LeRobotPolicyAdapter, summarize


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


def evaluate_batched(policy: LeRobotPolicyAdapter, task: str, seeds: list[int], envs: list) -> dict:
    """Success rate of `policy` on `seeds`, `len(envs)` episodes at a time; the result has `evaluate`'s keys."""
    stats: list[EpisodeStats] = []
    for start in range(0, len(seeds), len(envs)):
        stats += run_episode_wave(envs, policy, seeds[start:start + len(envs)])
    return {**summarize(stats), "task": task, "split": envs[0].unwrapped.split, "seeds": [s.seed for s in stats],
            "successes": [s.success for s in stats], "batch_size": len(envs)}
