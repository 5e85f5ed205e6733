"""Where a policy's episodes end: success and final lateral / yaw / depth error on validation seeds.

Tells whether a frozen base fails *locally* (a few clearances off, what takeovers and guidance can fix) or
globally (centimetres off).

    python benchmarks/base_errors.py --policy.path=<pretrained_model> [--task usb] [--split demo] [--episodes 6]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import lerobot_policy_prefflow  # noqa: E402,F401


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True)
    parser.add_argument("--task", default="usb")
    parser.add_argument("--split", default="demo", choices=["demo", "deploy"])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--episode-length", type=int, default=300)
    args = parser.parse_args()

    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.takeovers import GateConfig, LeRobotPolicyAdapter, env_config_for, run_takeover_episode

    env = make_env(args.task, args.split, 64, args.episode_length)
    policy = LeRobotPolicyAdapter(args.policy_path, env_config_for(args.task, args.split, 64, args.episode_length))
    print("| seed | success | lateral mm | yaw ° | depth mm | misalignment mm |\n|---|---|---|---|---|---|")
    for seed in episode_seeds("validation", args.episodes):
        stats = run_takeover_episode(env, policy, seed, GateConfig(max_takeovers=0))
        s = env.unwrapped.privileged_state()
        print(f"| {seed} | {stats.success} | {1e3 * s['lateral_err']:.2f} | {np.degrees(s['yaw_err']):.2f} | "
              f"{1e3 * s['insertion_depth']:.2f} | {1e3 * s['misalignment']:.2f} |")
    env.close()


if __name__ == "__main__":
    main()
