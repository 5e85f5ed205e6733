"""The held-out split of a conversion (`prefflow-pairs --holdout_fraction=F`), by source episode.

A seeded random share F of the takeover episodes that have windows (at least one, never all) goes to a second
dataset, `<output.root>_holdout`, with the same share of the demo episodes that have anchors (none when there is a
single one: the held-out side then has no anchors). Splitting by episode keeps every window of one rollout on one
side, so held-out windows are never near-copies of training windows. Both datasets record both sides' lists in
`meta/prefflow_pairs.json` under "split" (`split_record`); `prefflow-tune` reads them to refuse a held-out set that
overlaps a scorer's training data.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .plan import Plan
from .schema import PAIRS_META

HOLDOUT_SUFFIX = "_holdout"


def choose_holdout(episodes: Sequence[int], fraction: float, seed: int, stream: int = 0) -> list[int]:
    """round(F·n) of `episodes` (at least 1 and at most n − 1; none when F = 0 or n < 2), drawn with a generator
    seeded (seed, stream). Sorted; a function of the sorted episode list, F and the seed only."""
    pool = sorted({int(e) for e in episodes})
    n = len(pool)
    if fraction <= 0 or n < 2:
        return []
    k = min(n - 1, max(1, round(fraction * n)))
    rng = np.random.default_rng([int(seed), int(stream)])
    return sorted(int(e) for e in rng.choice(np.asarray(pool), size=k, replace=False))


def split_plan(plan: Plan, fraction: float, seed: int) -> tuple[Plan, Plan, dict]:
    """The training and held-out sub-plans of `plan` and the split's record (both sides' source episodes)."""
    takeover_eps = [u.episode for u in plan.units]
    held_takeovers = set(choose_holdout(takeover_eps, fraction, seed, stream=0))
    held_demos = set(choose_holdout(list(plan.anchors), fraction, seed, stream=1))

    def sub(keep_takeover, keep_demo) -> Plan:
        units = [u for u in plan.units if keep_takeover(u.episode)]
        anchors = {e: s for e, s in plan.anchors.items() if keep_demo(e)}
        stats = dict(plan.stats)
        stats.update(windows=sum(len(u.starts) for u in units), anchors=sum(len(s) for s in anchors.values()),
                     episodes_with_pairs=len(units), demo_episodes_with_anchors=len(anchors))
        return Plan(units, plan.segments, anchors, stats)

    train = sub(lambda e: e not in held_takeovers, lambda e: e not in held_demos)
    holdout = sub(lambda e: e in held_takeovers, lambda e: e in held_demos)
    record = {
        "holdout_fraction": fraction, "holdout_seed": seed,
        "train": {"takeover_episodes": [u.episode for u in train.units], "demo_episodes": list(train.anchors)},
        "holdout": {"takeover_episodes": [u.episode for u in holdout.units],
                    "demo_episodes": list(holdout.anchors)},
    }
    return train, holdout, record


def holdout_location(root: Path, repo_id: str) -> tuple[Path, str]:
    """`<root>_holdout` and `<repo_id>_holdout`."""
    return root.parent / f"{root.name}{HOLDOUT_SUFFIX}", f"{repo_id}{HOLDOUT_SUFFIX}"


def read_pairs_meta(root: str | Path) -> dict | None:
    """A pairs dataset's `meta/prefflow_pairs.json`, or None when it has none (synthetic datasets)."""
    path = Path(root) / PAIRS_META
    return json.loads(path.read_text()) if path.is_file() else None


def source_episodes(meta: dict, output_episodes: Sequence[int] | None = None) -> dict[str, list[int]]:
    """The source takeover and demo episodes a pairs dataset holds: its side of the split, or (no split) every
    takeover episode with windows and every demo episode of its conversion (a superset of those with anchors).

    `output_episodes` (lerobot-train's `--dataset.episodes`: indices of the pairs dataset's own episodes, which are
    the takeover episodes in order, then the demo episodes) keeps only those.
    """
    split = meta.get("split")
    plan = meta.get("plan", {})
    if split and split.get("side") in ("train", "holdout"):
        side = split[split["side"]]
        takeovers = [int(e) for e in side["takeover_episodes"]]
        demos = [int(e) for e in side["demo_episodes"]]
    else:
        takeovers = [int(u[0]) for u in plan.get("units", [])]
        described = plan.get("demos") or {}
        demos = [int(e) for e in (described.get("episodes") or range(int(described.get("total_episodes") or 0)))]
    if output_episodes is not None:
        chosen = {int(i) for i in output_episodes}
        exact_demos = bool(split)  # without a split record, which demo episodes had anchors is not recorded
        demos = [e for i, e in enumerate(demos, start=len(takeovers)) if i in chosen] if exact_demos else demos
        takeovers = [e for i, e in enumerate(takeovers) if i in chosen]
    return {"takeover_episodes": takeovers, "demo_episodes": demos}
