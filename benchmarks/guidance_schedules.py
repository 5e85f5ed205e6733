"""Which guidance schedule and λ to deploy at pi05's 10 flow steps: a grid on validation seeds only.

Every row guides the same trained scorer with one `PrefflowConfig` variant (schedule, λ, normalisation,
gradient path), through the policy's public config overrides, on the same validation seeds with the same
per-episode flow noise (paired rows). λ = 0 is the frozen base. Episodes run in batched waves, as the
benchmark's evaluations do.

    python benchmarks/guidance_schedules.py --policy.path=<prefflow checkpoint> --task usb \
        --variants constant ramp last:3 posthoc constant+norm --weights 0 0.5 1 2 4 --episodes 20 \
        --json schedules.json --plot schedules.png

A variant is `<schedule>[:<n last steps>][+norm][+dps]`: `+norm` sets `normalize_guidance`, `+dps`
`guidance_gradient=through_velocity` (compiled guidance off). The best row is picked on these validation
seeds; evaluate it once on evaluation seeds elsewhere.
"""

from __future__ import annotations

import argparse

from common import add_sim_policy_args, sim_policy, success_cell, success_row, write_json


def variant_overrides(variant: str) -> dict:
    """`ramp`, `last:3`, `constant+norm`, `constant+dps` → the PrefflowConfig fields they set."""
    head, *flags = variant.split("+")
    kind, _, n = head.partition(":")
    overrides: dict = {"guidance_schedule": kind}
    if n:
        overrides["guidance_last_steps"] = int(n)
    for flag in flags:
        if flag == "norm":
            overrides["normalize_guidance"] = True
        elif flag == "dps":
            overrides.update(guidance_gradient="through_velocity", compile_guidance=False)
        else:
            raise ValueError(f"unknown variant flag {flag!r} in {variant!r}; use +norm or +dps")
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy", episodes=20)
    parser.add_argument("--variants", nargs="+", default=["constant", "ramp", "last:3", "posthoc"],
                        help="schedules to try, e.g. constant ramp last:3 posthoc constant+norm constant+dps")
    parser.add_argument("--weights", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0],
                        help="guidance weights λ (the frozen base, λ = 0, is always the first row)")
    parser.add_argument("--batch-size", type=int, default=10, help="episodes stepped together")
    parser.add_argument("--evaluate", type=int, default=0, metavar="N",
                        help="then run the frozen base, the paper's constant schedule at its best validation λ and "
                             "the chosen variant once on N evaluation seeds (paired: the same seeds and noise)")
    parser.add_argument("--validation-from", default=None, metavar="JSON",
                        help="take the validation rows from an earlier run's --json (same policy and grid) instead "
                             "of rolling them out again")
    parser.add_argument("--json", default=None, help="also write the table here")
    parser.add_argument("--plot", default=None, help="write a PNG: success against λ, a line per variant")
    args = parser.parse_args()
    if args.flow_steps is None:
        args.flow_steps = 10  # pi05's default: what this script is for
    try:
        grid = [("base", 0.0, {})] + [(v, w, variant_overrides(v)) for v in args.variants for w in args.weights]
    except ValueError as err:
        parser.error(str(err))

    from tqdm import tqdm

    from lerobot_prefflow.sim.evaluation import evaluate_batched
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    envs = [make_env(args.task, args.split, 64, args.episode_length) for _ in range(args.batch_size)]
    seeds = episode_seeds("validation", args.episodes)
    rows = _earlier_rows(args.validation_from, grid, len(seeds)) if args.validation_from else []
    for variant, weight, overrides in tqdm(grid if not rows else [], desc="variants × λ"):
        policy = sim_policy(args, guidance_weight=weight, **overrides)
        if policy.policy.name != "prefflow":
            parser.error(f"--policy.path must be a prefflow checkpoint (got type {policy.policy.name!r})")
        rows.append(success_row(evaluate_batched(policy, args.task, seeds, envs)["successes"], variant=variant,
                                guidance_weight=weight, overrides=overrides))
    best = max(rows[1:], key=lambda r: (r["successes"], -r["guidance_weight"]))
    paper = max((r for r in rows if r["variant"] == "constant"), default=None,
                key=lambda r: (r["successes"], -r["guidance_weight"]))
    evaluated = []
    if args.evaluate:
        picks = [rows[0]] + ([paper] if paper is not None and paper is not best else []) + [best]
        eval_seeds = episode_seeds("evaluation", args.evaluate)
        for r in tqdm(picks, desc="evaluation seeds"):
            result = evaluate_batched(sim_policy(args, guidance_weight=r["guidance_weight"], **r["overrides"]),
                                      args.task, eval_seeds, envs)
            evaluated.append(success_row(result["successes"],
                                         **{k: r[k] for k in ("variant", "guidance_weight", "overrides")}))
    for env in envs:
        env.close()

    print(f"| variant | λ | success ({args.task}, {args.split}, validation, {args.flow_steps} flow steps) "
          "| 95 % Wilson |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['guidance_weight']:g} | {success_cell(r)} |")
    print(f"chosen on validation: {best['variant']} λ={best['guidance_weight']:g} "
          f"({best['successes']}/{best['episodes']}; base {rows[0]['successes']}/{rows[0]['episodes']})")
    for r in evaluated:
        print(f"evaluation seeds: {r['variant']} λ={r['guidance_weight']:g}: {success_cell(r).replace(' |', '')}")
    if args.json:
        write_json(args.json, args, {"validation": rows, "evaluation": evaluated})
    if args.plot:
        plot(rows, args)


def _earlier_rows(path: str, grid: list, episodes: int) -> list[dict]:
    import json

    data = json.load(open(path))["rows"]
    rows = data["validation"] if isinstance(data, dict) else data
    if [(r["variant"], r["guidance_weight"], r["episodes"]) for r in rows] != [(v, w, episodes) for v, w, _ in grid]:
        raise SystemExit(f"--validation-from {path}: its rows are another grid or episode count than this call's")
    return rows


def plot(rows: list[dict], args) -> None:
    from lerobot_prefflow.extras import require_extra

    plt = require_extra("matplotlib.pyplot", "bench", "--plot")
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    base = rows[0]["successes"] / rows[0]["episodes"]
    ax.axhline(100 * base, color="k", ls="--", lw=1, label="frozen base")
    for variant in dict.fromkeys(r["variant"] for r in rows[1:]):
        pts = [r for r in rows if r["variant"] == variant]
        ax.plot([r["guidance_weight"] for r in pts], [100 * r["successes"] / r["episodes"] for r in pts],
                marker="o", label=variant)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("λ")
    ax.set_ylabel("validation success (%)")
    ax.set_title(f"{args.task}, {args.flow_steps} flow steps, {rows[0]['episodes']} validation episodes")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
