"""Calibrate sim v4's multi-cell gap: frozen-base success on ``deploy_cells`` as the cells' detector biases scale.

The successor of calibrate_deploy_bias.py for the multi-cell split (issue 20). Each scale multiplies every cell's
committed bias (``SplitSpec.bias_for(task, cell)``, the task's multiple included); scale 0 is the cells' looks
with an unbiased detector, which shows whether the base copes with boards and clamps it never saw. Episodes are
validation seeds (never the reported evaluation seeds), each in the cell its seed draws, stepped ``--batch-size``
at a time as prefflow-bench evaluates (sim/evaluation.py). Prints success with a 95 % Wilson interval, overall
and per cell, so the committed bias can be chosen from a table (target: 55-75 % overall).

    python benchmarks/calibrate_cell_bias.py --policy.path=<pretrained_model> --task usb --scales 0 1 1.25 \
        --episodes 40 [--flow-steps 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
from common import add_sim_policy_args, sim_policy


def scaled_split(split, scale: float):
    """`split` with every cell's bias (and the shared bias) multiplied by `scale`."""
    cells = tuple(dataclasses.replace(c, bias=tuple(scale * b for b in c.bias)) for c in split.cells)
    return dataclasses.replace(split, cells=cells, port_estimate_bias=tuple(scale * b for b in split.port_estimate_bias))


def seed_cells(task: str, split: str, seeds: list[int]) -> list[str]:
    """The cell each seed draws (state-only env: the draw does not depend on rendering)."""
    from lerobot_prefflow.sim.recording import make_env

    env = make_env(task, split, observation_type="agent_pos")
    cells = []
    try:
        for seed in seeds:
            env.reset(seed=seed)
            cells.append(env.unwrapped.cell)
    finally:
        env.close()
    return cells


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy_cells", episodes=40)
    parser.add_argument("--scales", type=float, nargs="+", default=[0.0, 1.0],
                        help="multiples of the committed cell biases (default: 0 1)")
    parser.add_argument("--batch-size", type=int, default=10, help="episodes per batched policy call")
    parser.add_argument("--json", default=None, help="also write the table here")
    args = parser.parse_args()

    from lerobot_prefflow.experiments.stats import wilson_interval
    from lerobot_prefflow.sim.evaluation import evaluate_batched
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.tasks import get_split

    committed = get_split(args.split)
    if not committed.cells:
        parser.error(f"--split {args.split} has no cells; use calibrate_deploy_bias.py for single-cell splits")
    policy = sim_policy(args)
    seeds = episode_seeds("validation", args.episodes)
    cells = seed_cells(args.task, args.split, seeds)
    envs = [make_env(args.task, args.split, 64, args.episode_length) for _ in range(min(args.batch_size, len(seeds)))]
    rows = []
    try:
        for scale in args.scales:
            split = scaled_split(committed, scale)
            for env in envs:
                env.unwrapped.split_spec = split
            result = evaluate_batched(policy, args.task, seeds, envs)
            ok = result["successes"]
            per_cell = {c: [int(s) for s, sc in zip(ok, cells, strict=True) if sc == c] for c in committed.cell_names}
            k = int(sum(ok))
            rows.append({"scale": scale, "successes": k, "episodes": len(ok),
                         "wilson95": list(wilson_interval(k, len(ok))),
                         "per_cell": {c: {"successes": sum(v), "episodes": len(v),
                                          "bias_mm_deg": _mm_deg(split.bias_for(args.task, c))}
                                      for c, v in per_cell.items()}})
            print(f"scale {scale:g}: {k}/{len(ok)}", flush=True)
    finally:
        for env in envs:
            env.close()
    names = committed.cell_names
    print(f"\n| bias scale | success ({args.task}, {args.split}) | 95 % Wilson | "
          + " | ".join(f"{c} (bias x mm, y mm, yaw °)" for c in names) + " |\n|---|---|---|" + "---|" * len(names))
    for r in rows:
        cols = [f"{r['per_cell'][c]['successes']}/{r['per_cell'][c]['episodes']} "
                f"({', '.join(f'{v:+.2f}' for v in r['per_cell'][c]['bias_mm_deg'])})" for c in names]
        lo, hi = r["wilson95"]
        print(f"| {r['scale']:g} | {r['successes']}/{r['episodes']} | [{100 * lo:.0f}, {100 * hi:.0f}] % | "
              + " | ".join(cols) + " |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "split": args.split, "policy": args.policy_path,
                       "flow_steps": args.flow_steps, "seeds": seeds, "cells": cells, "rows": rows}, f, indent=2)


def _mm_deg(bias) -> list[float]:
    return [1e3 * float(bias[0]), 1e3 * float(bias[1]), float(np.degrees(bias[2]))]


if __name__ == "__main__":
    main()
