"""One task's frozen / PreferenceFlow / constant correction / shuffled context on a multi-cell split, per cell.

    python benchmarks/cells_protocol.py --workdir <prefflow-bench workdir> --task usb [--scorer full_s0] \
        [--val 20] [--episodes 50] [--json out.json]

The `main_cells` protocol without Intervention BC and QGF (which train a base and a critic), on the stages a
`prefflow-bench --preset=main_cells --stage=scorers` run left in `--workdir`: λ from (0.25, 0.5, 1, 2, 4) and the
constant's scale from (0.5, 1, 2) on `--val` validation seeds (ties → the smaller), then `--episodes` evaluation
seeds per method at the checkpoints' 10 flow steps, batched 10 at a time as prefflow-bench evaluates. A seeded
episode's cell is `seed % 4`, so the per-cell counts come from the seeds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

LAMBDAS = (0.25, 0.5, 1.0, 2.0, 4.0)
SCALES = (0.5, 1.0, 2.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--task", default="usb")
    parser.add_argument("--split", default="deploy_cells")
    parser.add_argument("--scorer", default="full_s0", help="the scorer stage's folder under <task>/<split>/scorers")
    parser.add_argument("--val", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    from lerobot_prefflow.experiments.controls import constant_offset
    from lerobot_prefflow.experiments.stages import StageResult
    from lerobot_prefflow.experiments.stats import wilson_interval
    from lerobot_prefflow.sim.evaluation import evaluate_batched
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.takeovers import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim.tasks import get_split

    task_dir = args.workdir / args.task
    scorer = StageResult("scorer", task_dir / args.split / "scorers" / args.scorer, "", True, {})
    offset = constant_offset(scorer, StageResult("pairs", task_dir / args.split / "pairs", "", True, {}))
    cells = get_split(args.split).cell_names
    envs = [make_env(args.task, args.split, 64) for _ in range(10)]
    env_cfg = env_config_for(args.task, args.split, 64)

    def run(model: Path, overrides: dict, purpose: str, n: int) -> tuple[list[bool], list[int]]:
        adapter = LeRobotPolicyAdapter(model, env_cfg, overrides=overrides)
        result = evaluate_batched(adapter, args.task, episode_seeds(purpose, n), envs)
        return [bool(s) for s in result["successes"]], result["seeds"]

    model = scorer.path / "model"
    constant = {"inference_mode": "base", "action_offset": offset}
    val = {f"prefflow λ={lam}": sum(run(model, {"guidance_weight": lam}, "validation", args.val)[0]) for lam in LAMBDAS}
    val |= {f"constant ×{s}": sum(run(model, {**constant, "action_offset_scale": s}, "validation", args.val)[0])
            for s in SCALES}
    lam = max((val[f"prefflow λ={v}"], -v, v) for v in LAMBDAS)[2]
    scale = max((val[f"constant ×{s}"], -s, s) for s in SCALES)[2]
    print(f"validation ({args.val} seeds): {val}; chosen λ {lam}, scale {scale}", flush=True)
    methods = {"frozen": (task_dir / "deployed_base" / "model", {}),
               "PreferenceFlow": (model, {"guidance_weight": lam}),
               "constant correction": (model, {**constant, "action_offset_scale": scale}),
               "shuffled context": (model, {"guidance_weight": lam, "shuffle_context": True})}
    rows = {}
    for name, (path, overrides) in methods.items():
        ok, seeds = run(path, overrides, "evaluation", args.episodes)
        rows[name] = {"successes": sum(ok), "episodes": len(ok), "wilson95": list(wilson_interval(sum(ok), len(ok))),
                      "per_cell": {c: [sum(o for o, s in zip(ok, seeds, strict=True) if s % len(cells) == i),
                                       sum(1 for s in seeds if s % len(cells) == i)] for i, c in enumerate(cells)}}
        print(name, rows[name]["successes"], flush=True)
    for env in envs:
        env.close()
    print(f"\n| method ({args.task}, {args.split}, {args.scorer}) | success | 95 % Wilson | "
          + " | ".join(cells) + " |\n|---|---|---|" + "---|" * len(cells))
    for name, r in rows.items():
        lo, hi = r["wilson95"]
        print(f"| {name} | {r['successes']}/{r['episodes']} | [{100 * lo:.0f}, {100 * hi:.0f}] % | "
              + " | ".join(f"{k}/{n}" for k, n in r["per_cell"].values()) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "offset": offset,
                                               "validation": val, "lambda": lam, "scale": scale, "rows": rows},
                                              indent=2))


if __name__ == "__main__":
    main()
