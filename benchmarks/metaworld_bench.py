"""(Not `metaworld.py`: run as a file, that name would shadow the `metaworld` package.)

Meta-World through `--env.type=prefflow_metaworld`: rendered env steps per second at several image sizes and
render settings (all envs built first, then timed in interleaved rounds, best round kept), and the scripted
expert's success per task. Needs the `[metaworld]` extra (docs/metaworld.md).

    python benchmarks/metaworld_bench.py speed --task assembly-v3
    python benchmarks/metaworld_bench.py expert --tasks assembly-v3 peg-insert-side-v3 --episodes 10 --out expert.json
    python benchmarks/metaworld_bench.py open-loop --policy.path=<base checkpoint> --task assembly-v3 --episodes 5

`open-loop`: the scripted expert drives validation episodes (seeds 200 000 on) and at every `--every`-th step the
base predicts its chunk at the expert's observation. Its first `n_action_steps` actions are compared with what the
expert then did, per quarter of the episode: the actions' mean squared error and how far apart the two would move
the hand (the actions summed, times Meta-World's 1 cm per unit action; the hand follows a few steps late, so this
is the commanded, not the reached, displacement). Beside it, a goal-blind reference: another of the episodes' expert
actions at the same fraction of its length. A base near that reference does not read where the goal is; one that
reads it and still fails in closed loop errs far less than it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path, print_and_save, print_table  # noqa: E402

# (image size, shadow map, multisamples): LeRobot's render (480, Meta-World's 4096 and 4), the size alone, ours.
SPEED_SETTINGS = [(480, 4096, 4), (64, 4096, 4), (480, 512, 0), (64, 512, 0), (96, 512, 0)]


def speed(task: str, steps: int, rounds: int) -> dict:
    import numpy as np

    from lerobot_prefflow.metaworld.env import make_env

    envs = {}
    for size, shadow, samples in SPEED_SETTINGS:
        env = make_env(task, image_size=size, shadow_size=shadow, offscreen_samples=samples)
        env.reset(seed=0)
        envs[(size, shadow, samples)] = env
    best = dict.fromkeys(envs, 0.0)
    hold = np.zeros(4, np.float32)
    for _ in range(rounds):
        for key, env in envs.items():
            start = time.perf_counter()
            for _ in range(steps):
                env.step(hold)
            best[key] = max(best[key], steps / (time.perf_counter() - start))
    for env in envs.values():
        env.close()
    rows = [[size, shadow, samples, rate] for (size, shadow, samples), rate in best.items()]
    print_table(f"{task}: rendered env steps/s (best of {rounds} rounds of {steps})",
                ["image px", "shadow map", "multisamples", "steps/s"], rows)
    return {"task": task, "steps_per_round": steps, "rounds": rounds,
            "rows": [dict(zip(["image_size", "shadow_size", "offscreen_samples", "steps_per_s"], r)) for r in rows]}


def expert(tasks: list[str], episodes: int, seed: int, image_size: int) -> dict:
    from lerobot_prefflow.metaworld.env import make_env
    from lerobot_prefflow.metaworld.expert import run_episode

    results = {}
    for task in tasks:
        env = make_env(task, image_size=image_size)
        start = time.perf_counter()
        runs = [run_episode(env, seed=seed + i) for i in range(episodes)]
        seconds = time.perf_counter() - start
        env.close()
        results[task] = {"successes": sum(r.success for r in runs), "episodes": episodes,
                         "steps": [r.steps for r in runs], "seconds": round(seconds, 1)}
    print_table(f"Scripted expert, seeds {seed}..{seed + episodes - 1}, {image_size} px",
                ["task", "successes", "mean steps", "s"],
                [[t, f"{r['successes']}/{r['episodes']}", sum(r["steps"]) / episodes, r["seconds"]]
                 for t, r in results.items()])
    return {"seed": seed, "image_size": image_size, "tasks": results}


def open_loop(policy_path: str, task: str, episodes: int, every: int, image_size: int) -> dict:
    import numpy as np

    from lerobot_prefflow.metaworld.configuration import PrefFlowMetaworldEnvConfig
    from lerobot_prefflow.metaworld.env import make_env
    from lerobot_prefflow.metaworld.expert import run_episode
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter
    from lerobot_prefflow.sim.seeds import episode_seeds

    policy = LeRobotPolicyAdapter(policy_path, PrefFlowMetaworldEnvConfig(task=task, image_size=image_size))
    n = policy.policy.config.n_action_steps
    env = make_env(task, image_size=image_size)
    quarters: list[list] = [[] for _ in range(4)]
    episodes_actions: list[np.ndarray] = []
    for seed in episode_seeds("validation", episodes):
        frames: list = []
        result = run_episode(env, seed, on_frame=lambda o, a, h: frames.append((o, np.asarray(a, np.float32))))
        expert_actions = np.stack([a for _, a in frames])
        episodes_actions.append(expert_actions)
        for t in range(0, len(frames) - n + 1, every):
            policy.reset()
            if hasattr(policy, "seed"):
                policy.seed(seed * 1000 + t)  # the flow noise: a rerun is identical
            chunk = np.stack([np.clip(np.asarray(policy.act(frames[t][0], env.unwrapped.task_description),
                                                 np.float32).reshape(-1), -1, 1) for _ in range(n)])
            target = expert_actions[t:t + n]
            mse = float(np.mean((chunk - target) ** 2))
            move_cm = float(np.linalg.norm((chunk[:, :3] - target[:, :3]).sum(0)))  # 1 cm per unit action and step
            quarters[min(3, 4 * t // len(frames))].append((mse, move_cm, bool(result.success)))
    env.close()
    # A goal-blind reference: another of these episodes' expert actions at the same fraction of its length, i.e. what
    # a policy that knows the phase but not where this episode's objects are would do.
    blind: list[list] = [[] for _ in range(4)]
    for i, a in enumerate(episodes_actions):
        for t in range(0, len(a) - n + 1, every):
            for j, b in enumerate(episodes_actions):
                if j != i:
                    u = min(round(t / len(a) * len(b)), len(b) - n)
                    blind[min(3, 4 * t // len(a))].append(float(np.linalg.norm((a[t:t + n, :3] - b[u:u + n, :3]).sum(0))))
    rows = []
    for q, vals in enumerate(quarters):
        if vals:
            rows.append({"quarter": q + 1, "chunks": len(vals), "action_mse": float(np.mean([v[0] for v in vals])),
                         "commanded_displacement_gap_cm": float(np.mean([v[1] for v in vals])),
                         "goal_blind_gap_cm": float(np.mean(blind[q])) if blind[q] else None})
    print_table(f"Open-loop chunks of {policy_path} along the scripted expert, {task}, {episodes} validation "
                f"episodes, every {every} steps, first {n} actions",
                ["quarter of the episode", "chunks", "action MSE", "displacement gap (cm)", "goal-blind gap (cm)"],
                [[r["quarter"], r["chunks"], f"{r['action_mse']:.4f}", f"{r['commanded_displacement_gap_cm']:.2f}",
                  "—" if r["goal_blind_gap_cm"] is None else f"{r['goal_blind_gap_cm']:.2f}"] for r in rows])
    return {"policy": policy_path, "task": task, "episodes": episodes, "every": every, "n_action_steps": n,
            "image_size": image_size, "quarters": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    p_speed = sub.add_parser("speed", help="rendered env steps/s per image size and render setting")
    p_speed.add_argument("--task", default="assembly-v3")
    p_speed.add_argument("--steps", type=int, default=20, help="steps per timed round")
    p_speed.add_argument("--rounds", type=int, default=3)
    p_expert = sub.add_parser("expert", help="the scripted expert's success per task")
    p_expert.add_argument("--tasks", nargs="+", default=["assembly-v3"])
    p_expert.add_argument("--episodes", type=int, default=10)
    p_expert.add_argument("--seed", type=int, default=0)
    p_expert.add_argument("--image-size", type=int, default=64)
    p_open = sub.add_parser("open-loop", help="the base's chunks against the scripted expert's actions, per phase")
    p_open.add_argument("--policy.path", dest="policy_path", required=True, type=existing_path,
                        help="a base checkpoint (pretrained_model)")
    p_open.add_argument("--task", default="assembly-v3")
    p_open.add_argument("--episodes", type=int, default=5, help="validation episodes (seeds 200 000 on)")
    p_open.add_argument("--every", type=int, default=5, help="predict a chunk every this many steps")
    p_open.add_argument("--image-size", type=int, default=64, help="as the base was trained (--set image_size)")
    for p in (p_speed, p_expert, p_open):
        p.add_argument("--out", help="also write the result as JSON here")
    args = parser.parse_args()
    if args.what == "speed":
        res = speed(args.task, args.steps, args.rounds)
    elif args.what == "open-loop":
        res = open_loop(args.policy_path, args.task, args.episodes, args.every, args.image_size)
    else:
        res = expert(args.tasks, args.episodes, args.seed, args.image_size)
    print_and_save(res, args.out)


if __name__ == "__main__":
    main()
