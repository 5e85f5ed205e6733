"""Frozen base and PreferenceFlow against the number of flow steps T (issue 19's sweep over T ∈ {1, 3, 10}).

One trained scorer, validation seeds only, batched waves with paired per-episode noise: for each T the frozen base
(λ = 0) and the paper's `constant` schedule at each λ; the figure shows the base and, per T, the best λ.

    python benchmarks/flow_steps_sweep.py --policy.path=<prefflow checkpoint> --task usb --steps 1 3 10 \
        --weights 0.5 1 2 --episodes 50 --json sweep.json --plot sweep.png
"""

from __future__ import annotations

import argparse

from common import add_sim_policy_args, sim_policy, success_cell, success_row, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy", episodes=50)
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 3, 10], help="flow steps T to try")
    parser.add_argument("--weights", type=float, nargs="+", default=[0.5, 1.0, 2.0], help="λ of the constant schedule")
    parser.add_argument("--batch-size", type=int, default=10, help="episodes stepped together")
    parser.add_argument("--json", default=None)
    parser.add_argument("--plot", default=None)
    args = parser.parse_args()

    from tqdm import tqdm

    from lerobot_prefflow.sim.evaluation import evaluate_batched
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    envs = [make_env(args.task, args.split, 64, args.episode_length) for _ in range(args.batch_size)]
    seeds = episode_seeds("validation", args.episodes)
    rows = []
    for steps, weight in tqdm([(s, w) for s in args.steps for w in [0.0, *args.weights]], desc="T × λ"):
        policy = sim_policy(args, num_inference_steps=steps, guidance_weight=weight, guidance_schedule="constant")
        rows.append(success_row(evaluate_batched(policy, args.task, seeds, envs)["successes"], flow_steps=steps,
                                guidance_weight=weight))
    for env in envs:
        env.close()
    print(f"| flow steps T | λ | success ({args.task}, {args.split}, validation) | 95 % Wilson |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['flow_steps']} | {r['guidance_weight']:g} | {success_cell(r)} |")
    if args.json:
        write_json(args.json, args, rows)
    if args.plot:
        plot(rows, args)


def plot(rows: list[dict], args) -> None:
    from lerobot_prefflow.extras import require_extra

    plt = require_extra("matplotlib.pyplot", "bench", "--plot")
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for label, pick in (("frozen base", lambda rs: [r for r in rs if r["guidance_weight"] == 0]),
                        ("PreferenceFlow (best λ per T)",
                         lambda rs: [max((r for r in rs if r["guidance_weight"] > 0), key=lambda r: r["successes"])])):
        pts = [pick([r for r in rows if r["flow_steps"] == t])[0] for t in args.steps]
        ax.errorbar(args.steps, [100 * p["successes"] / p["episodes"] for p in pts],
                    yerr=[[100 * (p["successes"] / p["episodes"] - p["wilson95"][0]) for p in pts],
                          [100 * (p["wilson95"][1] - p["successes"] / p["episodes"]) for p in pts]],
                    marker="o", capsize=3, label=label)
    ax.set_xscale("log")
    ax.set_xticks(args.steps, [str(t) for t in args.steps])
    ax.set_xlabel("flow steps T")
    ax.set_ylabel("validation success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{args.task}, {rows[0]['episodes']} validation episodes per point")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
