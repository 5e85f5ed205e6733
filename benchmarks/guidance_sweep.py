"""Guided success on validation seeds over a grid of flow steps × guidance weights (one trained scorer).

Why the number of Euler steps matters: pi05's sampler re-predicts the chunk at every step, and a confident frozen
velocity field pulls a guided x_t back to its own clean estimate, so with T steps mostly the last step's guidance
survives (about λ/T·∇F). With one step the single guided update acts on the clean estimate whole. This script
measures it, and two diagnostics that locate the harm when guidance does not help:

- ``--mask z`` (or ``z+yaw``, ...) leaves those action dims unguided (``--policy.guided_dims`` without them: a
  probe of which dims hurt);
- ``--oracle-offset`` adds the true detector correction (privileged) to every action of the unguided policy: the
  best that a constant, local action correction could do for this base.

    python benchmarks/guidance_sweep.py --policy.path=<prefflow checkpoint> --task usb \
        --steps 1 3 --weights 0 0.5 1 2 --episodes 20
"""

from __future__ import annotations

import argparse

from common import add_sim_policy_args, sim_policy, write_json

DIMS = {"x": 0, "y": 1, "z": 2, "yaw": 3}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy", episodes=20)
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 3], help="flow steps to try (default: 1 3)")
    parser.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0],
                        help="guidance weights λ (default: 0 0.5 1 2)")
    parser.add_argument("--mask", default="", help="'+'-separated action dims whose ∇F is zeroed, e.g. z or z+yaw")
    parser.add_argument("--oracle-offset", action="store_true",
                        help="unguided policy + the true detector correction on every action (diagnostic)")
    parser.add_argument("--seed-offset", type=int, default=0, help="first validation seed's offset in its range")
    parser.add_argument("--json", default=None, help="also write the table here")
    args = parser.parse_args()

    import torch
    from tqdm import tqdm

    from lerobot_prefflow.experiments.stats import wilson_interval
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    masked = [name for name in args.mask.split("+") if name]
    for name in masked:
        if name not in DIMS:
            parser.error(f"--mask: unknown action dim {name!r}; use {'+'.join(DIMS)}")
    guided_dims = [d for name, d in DIMS.items() if name not in masked] if masked else None

    env = make_env(args.task, args.split, 64, args.episode_length)
    sim = env.unwrapped
    seeds = episode_seeds("validation", args.episodes, args.seed_offset)
    grid = [(s, 0.0) for s in args.steps] if args.oracle_offset else [(s, w) for s in args.steps for w in args.weights]
    rows = []
    for steps, weight in grid:
        policy = sim_policy(args, num_inference_steps=steps, guidance_weight=weight, guided_dims=guided_dims)
        if policy.policy.name != "prefflow":
            parser.error(f"--policy.path must be a prefflow checkpoint (got type {policy.policy.name!r})")
        successes = 0
        for seed in tqdm(seeds, desc=f"steps {steps} λ {weight:g}", leave=False):
            obs, _ = env.reset(seed=seed)
            policy.reset()
            torch.manual_seed(seed)  # the same flow noise for every row: paired comparisons, reproducible table
            correction = sim.true_port_in_frame()
            done, info = False, {}
            while not done:
                action = policy.act(obs, sim.task_description)
                if args.oracle_offset:
                    action = action + correction.astype(action.dtype)
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
            successes += bool(info["is_success"])
        lo, hi = wilson_interval(successes, len(seeds))
        rows.append({"flow_steps": steps, "guidance_weight": weight, "successes": successes, "episodes": len(seeds),
                     "wilson95": [lo, hi]})
    env.close()
    what = "oracle offset" if args.oracle_offset else "λ"
    print(f"| flow steps | {what} | success ({args.task}, {args.split}{', mask ' + args.mask if args.mask else ''}) "
          "| 95 % Wilson |\n|---|---|---|---|")
    for r in rows:
        w = "on" if args.oracle_offset else f"{r['guidance_weight']:g}"
        print(f"| {r['flow_steps']} | {w} | {r['successes']}/{r['episodes']} | "
              f"[{100 * r['wilson95'][0]:.0f}, {100 * r['wilson95'][1]:.0f}] % |")
    if args.json:
        write_json(args.json, args, rows)


if __name__ == "__main__":
    main()
