"""What the guidance does to the chunks along deployed episodes, against the correction the detector calls for.

The unguided policy drives (so every row sees the same states); at each replanning step the chunk is also sampled
with guidance weight λ from the same noise, and the mean difference over the scored steps is recorded in
millimetres and degrees, split by phase (above the port vs at or in it). The "needed" column is the true port in
the detector's frame (privileged): what a demo-trained base, aiming at the frame's origin, is off by.

    python benchmarks/guidance_shift.py --policy.path=<prefflow checkpoint> --task usb --flow-steps 1 \
        --weight 1 --episodes 3 --max-steps 120
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (  # noqa: E402
    add_sim_policy_args,
    check_sim_args,
    open_sim_policy,
    policy_observation,
    sim_policy,
    write_json,
)

NEAR_PORT = 0.005  # m above the board: below this a row counts as "at or in the port"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy", episodes=3)
    parser.add_argument("--weight", type=float, default=1.0, help="guidance weight λ of the guided chunk")
    parser.add_argument("--max-steps", type=int, default=120, help="env steps per episode (default: 120)")
    parser.add_argument("--json", default=None, help="also write every row here")
    args = parser.parse_args()
    check_sim_args(parser, args)

    import torch

    from lerobot_prefflow.sim.seeds import episode_seeds

    env, adapter = open_sim_policy(args, **{"guidance.weight": 0.0})
    sim, policy = env.unwrapped, adapter.policy
    if not hasattr(policy.config, "guidance"):
        parser.error(f"--policy.path must be a prefflow checkpoint (got type {policy.config.type!r})")
    policies = {0.0: policy, args.weight: sim_policy(args, **{"guidance.weight": args.weight}).policy}
    k = policy.config.scored_steps
    rows = []
    for seed in episode_seeds("validation", args.episodes):
        obs, _ = env.reset(seed=seed)
        adapter.reset()
        torch.manual_seed(seed)
        needed = sim.true_port_in_frame()
        queue: list = []
        for _ in range(args.max_steps):
            if not queue:
                observation = policy_observation(adapter, [obs], sim.task_description)
                noise = policy.backbone.sample_noise(1, "cpu")
                chunks = {}
                for weight, weighted in policies.items():
                    with torch.inference_mode():
                        chunk = weighted.predict_action_chunk(observation, noise=noise.clone())
                    chunks[weight] = adapter.postprocessor(chunk).numpy()[0]  # (H, 4) action units
                shift = (chunks[args.weight] - chunks[0.0])[:k].mean(0)
                rows.append({"seed": seed, "height": float(-sim.port_errors()["insertion_depth"]),
                             "shift": shift.tolist(), "needed": needed.tolist()})
                queue = list(chunks[0.0][: policy.config.n_action_steps])
            obs, _, terminated, truncated, _ = env.step(queue.pop(0))
            if terminated or truncated:
                break
    env.close()

    print(f"| phase ({args.task}, λ {args.weight:g}, {policy.config.num_inference_steps or 'config'} flow steps) | "
          "chunks | mean shift x, y, z mm | yaw ° | needed x, y mm | yaw ° |\n|---|---|---|---|---|---|")
    for name, near in (("above the port (> 5 mm)", False), ("at or in the port (≤ 5 mm)", True)):
        sel = [r for r in rows if (r["height"] <= NEAR_PORT) == near]
        if not sel:
            continue
        shift, needed = np.array([r["shift"] for r in sel]), np.array([r["needed"] for r in sel])
        s, n = shift.mean(0), needed.mean(0)
        print(f"| {name} | {len(sel)} | {1e3 * s[0]:+.2f}, {1e3 * s[1]:+.2f}, {1e3 * s[2]:+.2f} | "
              f"{np.degrees(s[3]):+.3f} | {1e3 * n[0]:+.2f}, {1e3 * n[1]:+.2f} | {np.degrees(n[3]):+.2f} |")
    if args.json:
        write_json(args.json, args, rows)


if __name__ == "__main__":
    main()
