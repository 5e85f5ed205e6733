"""Paired statistics over training seeds × evaluation episodes (issue 29, item 4).

Every method of one run is evaluated on the same evaluation seeds, and each episode seeds the policy's noise
from its own seed, so two methods' outcomes on one seed form a pair. Nothing here pools episodes as if they
were independent across methods:

- `mcnemar_exact`: the exact two-sided McNemar test on the discordant pairs of one task (all seeds' pairs);
- `paired_bootstrap`: the mean paired difference (method − reference, in percentage points, averaged over
  tasks), with a bootstrap interval that resamples training seeds, then episodes within each task. When every
  seed was evaluated on the same evaluation seeds (the benchmark's crossed design: one episode list, replayed
  by each training seed), an episode is drawn once and kept in every seed, because its start state is shared:
  resampling it per seed would count a frozen base that every seed replays as new trials;
- `mean_bootstrap`: the same resampling for one method's task-mean success.

The input is `outcomes[seed][task] = {episode_seed: success}` per method, read from each run's results.json.
"""

from __future__ import annotations

import math

import numpy as np

Outcomes = dict[int, dict[str, dict[int, bool]]]  # training seed → task → evaluation seed → success


class MissingOutcomesError(ValueError):
    """A results file that has success rates but not the per-episode outcomes the paired statistics need."""


def outcomes_of(run: dict, method: str, source: str = "results.json") -> dict[str, dict[int, bool]]:
    """task → {evaluation seed: success} of `method` in one run, or a clear error."""
    cells = run.get("methods", {}).get(method)
    if cells is None:
        raise KeyError(method)
    out = {}
    for task, cell in cells.items():
        pairs = cell.get("outcomes")
        if not pairs:
            raise MissingOutcomesError(
                f"{source}: {method} on {task} has no per-episode outcomes ('outcomes': [[seed, success], ...]), "
                "so no paired statistic can be computed. Rerun the evaluations with this version of prefflow-bench "
                "(it writes them; cached evaluations are read again, not rerun).")
        out[task] = {int(s): bool(ok) for s, ok in pairs}
    return out


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for b (method only) and c (reference only) discordant pairs."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def discordant(method: Outcomes, reference: Outcomes, task: str) -> tuple[int, int, int]:
    """(b, c, pairs) over every training seed: b = method succeeded and reference failed, c = the opposite."""
    b = c = n = 0
    for seed, tasks in method.items():
        ref = reference[seed][task]
        for ep, ok in tasks[task].items():
            if ep not in ref:
                raise ValueError(f"seed {seed}, {task}: evaluation seed {ep} is missing from the reference's "
                                 "episodes; the methods were not evaluated on the same seeds")
            b += ok and not ref[ep]
            c += ref[ep] and not ok
            n += 1
    return b, c, n


def _paired_arrays(method: Outcomes, reference: Outcomes | None, tasks: list[str]) -> dict:
    """seed → task → array of per-episode values (difference in {-1, 0, 1}, or success in {0, 1})."""
    out = {}
    for seed in sorted(method):
        out[seed] = {}
        for task in tasks:
            eps = sorted(method[seed][task])
            m = np.array([method[seed][task][e] for e in eps], dtype=float)
            out[seed][task] = m - np.array([reference[seed][task][e] for e in eps], dtype=float) \
                if reference is not None else m
    return out


def _shared_episodes(outcomes: Outcomes, task: str) -> bool:
    """Whether every training seed was evaluated on the same evaluation seeds for `task`."""
    lists = [sorted(tasks[task]) for tasks in outcomes.values()]
    return all(eps == lists[0] for eps in lists[1:])


def _bootstrap(values: dict, tasks: list[str], n_boot: int, rng: np.random.Generator,
               shared: dict[str, bool] | None = None) -> tuple[float, list[float]]:
    seeds = sorted(values)
    shared = shared or {}
    point = float(np.mean([np.mean([values[s][t].mean() for t in tasks]) for s in seeds]))
    draws = np.empty(n_boot)
    for i in range(n_boot):
        chosen = rng.choice(seeds, size=len(seeds), replace=True)
        # crossed design: one draw of the episodes per task, kept in every chosen seed
        common = {t: rng.integers(0, len(values[seeds[0]][t]), len(values[seeds[0]][t]))
                  for t in tasks if shared.get(t)}
        per_seed = []
        for s in chosen:
            per_task = []
            for t in tasks:
                v = values[s][t]
                idx = common[t] if t in common else rng.integers(0, len(v), len(v))
                per_task.append(v[idx].mean())
            per_seed.append(np.mean(per_task))
        draws[i] = np.mean(per_seed)
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return 100 * point, [100 * float(lo), 100 * float(hi)]


def paired_bootstrap(method: Outcomes, reference: Outcomes, tasks: list[str], n_boot: int = 2000,
                     seed: int = 0) -> dict:
    """Mean over tasks of (method − reference) success, in pp, with its 95 % hierarchical bootstrap interval."""
    shared = {t: _shared_episodes(method, t) for t in tasks}
    point, ci = _bootstrap(_paired_arrays(method, reference, tasks), tasks, n_boot, np.random.default_rng(seed),
                           shared)
    return {"difference_pp": point, "ci_pp": ci}


def mean_bootstrap(method: Outcomes, tasks: list[str], n_boot: int = 2000, seed: int = 0) -> dict:
    """Task-mean success (%) of one method with its 95 % bootstrap interval (seeds, then episodes)."""
    shared = {t: _shared_episodes(method, t) for t in tasks}
    point, ci = _bootstrap(_paired_arrays(method, None, tasks), tasks, n_boot, np.random.default_rng(seed), shared)
    return {"mean": point, "ci": ci}


def compare(methods: dict[str, Outcomes], reference: str, tasks: list[str], n_boot: int = 2000) -> dict:
    """Every method against `reference`: the paired difference with its interval, and McNemar per task."""
    ref = methods[reference]
    out = {"reference": reference, "methods": {}}
    for name, outcomes in methods.items():
        row = {"mean": mean_bootstrap(outcomes, tasks, n_boot)}
        if name != reference:
            row["vs_reference"] = paired_bootstrap(outcomes, ref, tasks, n_boot)
            row["mcnemar"] = {}
            for task in tasks:
                b, c, n = discordant(outcomes, ref, task)
                row["mcnemar"][task] = {"method_only": b, "reference_only": c, "pairs": n,
                                        "p": mcnemar_exact(b, c)}
        out["methods"][name] = row
    return out
