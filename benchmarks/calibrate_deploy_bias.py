"""Calibrate the deployment gap: frozen-base success on the ``deploy`` split as the detector bias is scaled.

Issue 4 asks for a frozen base that succeeds in roughly 55-75 % of deployment episodes while the expert stays
>= 95 %. The deploy split's detector bias (``SplitSpec.bias_for(task)``) is the knob; this script runs the base on
validation seeds (never the reported evaluation seeds) with the task's bias multiplied by each ``--scales`` value
and prints success with a 95 % Wilson interval and the final misalignment, so the committed bias can be chosen
from a table. Scale 0 is the deploy split's cameras and lighting with an unbiased (but noisier) detector.

    python benchmarks/calibrate_deploy_bias.py --policy.path=<pretrained_model> --task usb --flow-steps 1 \
        --scales 0 1 1.5 2 --episodes 20 [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
from common import add_sim_policy_args, open_sim_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy", episodes=20)
    parser.add_argument("--scales", type=float, nargs="+", default=[0.0, 1.0, 1.5, 2.0],
                        help="multiples of the split's committed detector bias (default: 0 1 1.5 2)")
    parser.add_argument("--json", default=None, help="also write the table here")
    args = parser.parse_args()

    from tqdm import tqdm

    from lerobot_prefflow.experiments.stats import wilson_interval
    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.takeovers import GateConfig, run_takeover_episode

    env, policy = open_sim_policy(args)
    base = env.unwrapped
    committed = dataclasses.replace(base.split_spec)
    rows = []
    for scale in args.scales:
        # The env applies the task's own multiple (`SplitSpec.task_bias_scale`) on top of `port_estimate_bias`.
        base.split_spec = dataclasses.replace(
            committed, port_estimate_bias=tuple(scale * b for b in committed.port_estimate_bias))
        bias = base.split_spec.bias_for(args.task)
        results = []
        for seed in tqdm(episode_seeds("validation", args.episodes), desc=f"scale {scale:g}", leave=False):
            stats = run_takeover_episode(env, policy, seed, GateConfig(max_takeovers=0))
            s = base.privileged_state()
            results.append((stats.success, s["misalignment"], s["insertion_depth"]))
        k = sum(r[0] for r in results)
        lo, hi = wilson_interval(k, len(results))
        rows.append({"scale": scale, "bias_mm_deg": [1e3 * bias[0], 1e3 * bias[1], float(np.degrees(bias[2]))],
                     "successes": k, "episodes": len(results), "wilson95": [lo, hi],
                     "median_misalignment_mm": float(1e3 * np.median([r[1] for r in results]))})
    env.close()
    print(f"| bias scale | bias (x mm, y mm, yaw °) | success ({args.task}, {args.split}) | 95 % Wilson | "
          "median final misalignment mm |\n|---|---|---|---|---|")
    for r in rows:
        b = r["bias_mm_deg"]
        print(f"| {r['scale']:g} | ({b[0]:+.2f}, {b[1]:+.2f}, {b[2]:+.2f}) | {r['successes']}/{r['episodes']} | "
              f"[{100 * r['wilson95'][0]:.0f}, {100 * r['wilson95'][1]:.0f}] % | {r['median_misalignment_mm']:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "split": args.split, "policy": args.policy_path, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
