"""Simulated evaluation: episodes/s one at a time (`evaluation.evaluate`) against batched waves (`evaluate_batched`).

    python benchmarks/eval_throughput.py --model <checkpoint dir> [--task charger] [--episodes 20]
        [--batch-sizes 5,10] [--guidance-weight 0.5] [--mode guided]

`--model` is any checkpoint the benchmark deploys (a `pi05_small` base or a `prefflow` scorer); both runs use the
same validation seeds, so the success counts must agree too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path, print_table  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, type=existing_path,
                        help="a deployed checkpoint folder (pretrained_model)")
    parser.add_argument("--task", default="charger")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--batch-sizes", default="5,10")
    parser.add_argument("--mode", default=None, help="prefflow inference_mode (base, guided, rerank)")
    parser.add_argument("--guidance-weight", dest="weight", type=float, default=None, help="--policy.guidance.weight")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    from lerobot_prefflow.rollout.evaluation import evaluate, evaluate_batched
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    overrides = {name: value for name, value in (("inference_mode", args.mode),
                                                 ("guidance.weight", args.weight)) if value is not None}
    adapter = LeRobotPolicyAdapter(args.model, env_config_for(args.task, "deploy"), overrides=overrides)
    seeds = episode_seeds("validation", args.episodes)
    rows, results = [], {}
    env = make_env(args.task, "deploy")
    start = time.perf_counter()
    seq = evaluate(adapter, args.task, args.episodes, purpose="validation", env=env)
    seq_s = time.perf_counter() - start
    env.close()
    results["1"] = {"seconds": seq_s, "successes": int(sum(seq["successes"]))}
    rows.append(["1 (one at a time)", f"{seq_s:.1f}", f"{args.episodes / seq_s:.2f}", "1.00",
                 str(results["1"]["successes"])])
    for bs in map(int, args.batch_sizes.split(",")):
        envs = [make_env(args.task, "deploy") for _ in range(bs)]
        start = time.perf_counter()
        res = evaluate_batched(adapter, args.task, seeds, envs)
        secs = time.perf_counter() - start
        for e in envs:
            e.close()
        same = sum(a == b for a, b in zip(res["successes"], seq["successes"], strict=True))
        results[str(bs)] = {"seconds": secs, "successes": int(sum(res["successes"])), "same_outcome": same}
        rows.append([str(bs), f"{secs:.1f}", f"{args.episodes / secs:.2f}", f"{seq_s / secs:.2f}",
                     f"{results[str(bs)]['successes']} ({same}/{args.episodes} episodes same outcome)"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    print_table(f"{args.task}, {args.episodes} validation episodes",
                ["batch", "seconds", "episodes/s", "speed-up", "successes"], rows)


if __name__ == "__main__":
    main()
