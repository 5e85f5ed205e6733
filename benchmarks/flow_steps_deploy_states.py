"""The frozen base's chunks at 1 and at T flow steps, on the same deployed states (issue 19, item 1).

    python benchmarks/flow_steps_deploy_states.py --policy.path=<pretrained_model> --task usb --split deploy \
        --episodes 20 --compare 1 10 [--drive 1] [--draws 8] [--json out.json]

Rolls the base out with `--drive` flow steps on validation seeds. At every chunk boundary it also samples
`--draws` chunks at each `--compare` step count from the same observation (fresh noise), and compares the mean of
the executed steps of each chunk with where the true port is in the detector frame (privileged,
`env.true_port_in_frame()`): the error of the mean over draws (what the sampler aims at), the spread over draws,
and the fraction of draws whose target is misaligned by more than the clearance (`sim.tasks.misalignment`,
taken in the detector frame, i.e. up to the sub-degree rotation between the frames). Rows are split into chunks
more and less than 5 mm above the board top.
"""

from __future__ import annotations

import argparse
import json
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
)

NEAR_PORT = 0.005


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy", episodes=20)
    parser.add_argument("--compare", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--drive", type=int, default=1, help="flow steps of the rollout itself")
    parser.add_argument("--draws", type=int, default=8)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    check_sim_args(parser, args)

    import torch

    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.tasks import misalignment

    torch.set_num_threads(1)
    env, adapter = open_sim_policy(args, num_inference_steps=args.drive)
    # one policy per step count, each built with its own `num_inference_steps` (a config override, as
    # lerobot-eval's --policy.num_inference_steps sets it); `adapter`'s processors serve them all
    samplers = {steps: sim_policy(args, num_inference_steps=steps).policy for steps in args.compare}
    sim, policy, cfg = env.unwrapped, adapter.policy, adapter.policy.config
    spec = sim.spec_task
    h = cfg.n_action_steps
    rows = []
    for seed in episode_seeds("validation", args.episodes):
        obs, _ = env.reset(seed=seed)
        adapter.reset()
        g = torch.Generator().manual_seed(seed)
        needed = sim.true_port_in_frame()
        queue: list = []
        success = False
        while True:
            if not queue:
                observation = policy_observation(adapter, [obs], sim.task_description)
                shape = (1, cfg.chunk_size, cfg.max_action_dim)
                row = {"seed": seed, "height": float(-sim.port_errors()["insertion_depth"]),
                       "needed": needed.tolist()}
                n = args.draws
                rep = {k: (v.repeat(n, *[1] * (v.dim() - 1)) if isinstance(v, torch.Tensor) else v)
                       for k, v in observation.items()}
                for steps in args.compare:
                    noise = torch.randn((n, *shape[1:]), generator=g)
                    with torch.inference_mode():
                        chunk = adapter.postprocessor(samplers[steps].predict_action_chunk(rep, noise=noise)).numpy()
                    target = chunk[:, :h].mean(1)  # (draws, 4) in the frame
                    err = target - needed
                    mis = [misalignment(spec, e[0], e[1], e[3]) for e in err]
                    row[f"T{steps}"] = {"mean_err": err.mean(0).tolist(), "spread": target.std(0).tolist(),
                                        "misaligned": float(np.mean([m > spec.clearance for m in mis])),
                                        "misalignment": float(np.mean(mis))}
                rows.append(row)
                noise = torch.randn(shape, generator=g)
                with torch.inference_mode():
                    chunk = adapter.postprocessor(policy.predict_action_chunk(observation, noise=noise)).numpy()[0]
                queue = list(chunk[:h])
            obs, _, terminated, truncated, info = env.step(queue.pop(0))
            if terminated or truncated:
                success = bool(info["is_success"])
                break
        for r in rows:
            if r["seed"] == seed:
                r["episode_success"] = success
    env.close()

    print(f"| phase ({args.task}, {args.split}, rollout at {args.drive} step(s)) | T | chunks | "
          "|mean error| x, y mm | yaw ° | spread over draws x, y mm | yaw ° | mean misalignment mm | "
          "draws misaligned > clearance |\n|---|---|---|---|---|---|---|---|---|")
    for name, near in (("above the port (> 5 mm)", False), ("at or in the port (≤ 5 mm)", True)):
        sel = [r for r in rows if (r["height"] <= NEAR_PORT) == near]
        if not sel:
            continue
        for steps in args.compare:
            e = np.abs(np.array([r[f"T{steps}"]["mean_err"] for r in sel])).mean(0)
            s = np.array([r[f"T{steps}"]["spread"] for r in sel]).mean(0)
            m = np.mean([r[f"T{steps}"]["misalignment"] for r in sel])
            f = np.mean([r[f"T{steps}"]["misaligned"] for r in sel])
            print(f"| {name} | {steps} | {len(sel)} | {1e3 * e[0]:.3f}, {1e3 * e[1]:.3f} | {np.degrees(e[3]):.3f} | "
                  f"{1e3 * s[0]:.3f}, {1e3 * s[1]:.3f} | {np.degrees(s[3]):.3f} | {1e3 * m:.3f} | {f:.2f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": rows}, fh, indent=2, default=str)


if __name__ == "__main__":
    main()
