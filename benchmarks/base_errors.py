"""Where a policy's episodes end: success and final lateral / yaw / depth error on validation seeds.

Tells whether a frozen base fails *locally* (a few clearances off, what takeovers and guidance can fix) or
globally (centimetres off).

    python benchmarks/base_errors.py --policy.path=<pretrained_model> [--task usb] [--split demo] [--episodes 6]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import add_sim_policy_args, check_sim_args, open_sim_policy  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="demo", episodes=6)
    args = parser.parse_args()
    check_sim_args(parser, args)

    from lerobot_prefflow.rollout.episodes import run_takeover_episode
    from lerobot_prefflow.rollout.gate import GateConfig
    from lerobot_prefflow.sim.seeds import episode_seeds

    env, policy = open_sim_policy(args)
    print("| seed | success | lateral mm | yaw ° | depth mm | misalignment mm |\n|---|---|---|---|---|---|")
    for seed in episode_seeds("validation", args.episodes):
        stats = run_takeover_episode(env, policy, seed, GateConfig(max_takeovers=0))
        s = env.unwrapped.privileged_state()
        print(f"| {seed} | {stats.success} | {1e3 * s['lateral_err']:.2f} | {np.degrees(s['yaw_err']):.2f} | "
              f"{1e3 * s['insertion_depth']:.2f} | {1e3 * s['misalignment']:.2f} |")
    env.close()


if __name__ == "__main__":
    main()
