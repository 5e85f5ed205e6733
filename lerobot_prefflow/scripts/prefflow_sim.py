"""``prefflow-sim``: demos, scripted takeovers, evaluation, videos and measurements for the insertion benchmark.

    prefflow-sim demos --task usb --episodes 50 --output.root=data/demos_usb
    prefflow-sim takeovers --policy.path=outputs/pi05_usb/pretrained_model --task usb --episodes 50 \
        --output.root=data/takeovers_usb
    prefflow-sim evaluate --policy.path=... --task usb --episodes 50 --split deploy
    prefflow-sim video --task usb --seed 0 --out usb.mp4
    prefflow-sim expert-eval --episodes 50          # expert success per task and split
    prefflow-sim speed                               # env steps/s, three cameras
    prefflow-sim montage --out docs/images/sim_tasks.png

Seeds: each command draws from its purpose's range in lerobot_prefflow/sim/seeds.py (demos 0+, takeovers
100000+, validation 200000+, evaluation 300000+); ``--seed-offset`` moves within the range.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from lerobot_prefflow.sim.tasks import SPLITS, TASKS


def _quiet_encoders() -> None:
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints a banner per video otherwise
    os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _add_common(p: argparse.ArgumentParser, split_default: str, tasks_all: bool = False) -> None:
    if tasks_all:
        p.add_argument("--task", default="all", choices=(*TASKS, "all"), help="connector task (default: all)")
    else:
        p.add_argument("--task", required=True, choices=TASKS, help="connector task")
    p.add_argument("--split", default=split_default, choices=SPLITS,
                   help=f"episode distribution (default: {split_default}); see lerobot_prefflow/sim/README.md")
    p.add_argument("--image-size", type=int, default=64, help="camera image side in pixels (default: 64)")
    p.add_argument("--episode-length", type=int, default=None, help="time limit in steps (default: 300)")
    p.add_argument("--seed-offset", type=int, default=0, help="offset into this command's seed range")


def _add_output(p: argparse.ArgumentParser) -> None:
    p.add_argument("--output.root", dest="root", required=True,
                   help="dataset folder to create (must not exist unless --overwrite)")
    p.add_argument("--output.repo_id", dest="repo_id", default=None,
                   help="dataset repo id label (default: local/prefflow_<kind>_<task>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --output.root")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _add_policy(p: argparse.ArgumentParser, required: bool) -> None:
    g = p.add_argument_group("policy")
    g.add_argument("--policy.path", dest="policy_path", default=None,
                   help="a LeRobot pretrained_model folder (config.json + model.safetensors + processors)")
    g.add_argument("--policy.device", dest="policy_device", default="cpu", help="torch device (default: cpu)")
    g.add_argument("--scripted-policy-bias", type=float, default=None,
                   help="instead of --policy.path, drive with a scripted stand-in policy whose localisation is "
                        "biased by this many clearances (smoke tests of the pipeline)")
    p.set_defaults(policy_required=required)


def _make_policy(args, env):
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.rollout.scripted_policy import BiasedScriptedPolicy

    if args.scripted_policy_bias is not None:
        return BiasedScriptedPolicy(env, bias=args.scripted_policy_bias, seed=args.seed_offset)
    if not args.policy_path:
        sys.exit("error: give --policy.path=<pretrained_model folder> (or --scripted-policy-bias=2 for a smoke run)")
    path = Path(args.policy_path)
    if not (path / "config.json").is_file():
        sys.exit(f"error: {path} has no config.json; point --policy.path at a folder written by save_pretrained "
                 "(e.g. outputs/train/<run>/checkpoints/last/pretrained_model)")
    env_cfg = env_config_for(args.task, args.split, args.image_size, args.episode_length)
    return LeRobotPolicyAdapter(path, env_cfg, device=args.policy_device)


def cmd_demos(args) -> int:
    from lerobot_prefflow.rollout.recording import record_demos

    try:
        summary = record_demos(args.task, args.episodes, args.root, repo_id=args.repo_id, split=args.split,
                               seed_offset=args.seed_offset, image_size=args.image_size,
                               episode_length=args.episode_length, overwrite=args.overwrite,
                               progress=not args.no_progress)
    except FileExistsError as e:
        sys.exit(f"error: {e}")
    print(f"wrote {summary['episodes']} expert demos ({args.task}, split={args.split}) to {summary['root']}; "
          f"mean length {summary['mean_length']:.1f} steps; expert failures skipped: {summary['failed_seeds']}")
    return 0


def cmd_takeovers(args) -> int:
    from lerobot_prefflow.rollout.recording import record_takeovers
    from lerobot_prefflow.sim import make_env

    env = make_env(args.task, args.split, args.image_size, args.episode_length)
    try:
        policy = _make_policy(args, env)
        summary = record_takeovers(policy, args.task, args.episodes, args.root, repo_id=args.repo_id,
                                   split=args.split, seed_offset=args.seed_offset, image_size=args.image_size,
                                   episode_length=args.episode_length, overwrite=args.overwrite,
                                   progress=not args.no_progress, require_takeover=args.require_takeover,
                                   env=env, videos_dir=args.videos)
    except FileExistsError as e:
        sys.exit(f"error: {e}")
    finally:
        env.close()
    for ep in summary["per_episode"]:
        print(f"seed {ep['seed']}: takeovers={ep['takeovers']} takeover_s={ep['takeover_seconds']:.2f} "
              f"success={ep['success']} reasons={','.join(ep['reasons']) or '-'}")
    print(f"{args.task}/{args.split}: {summary['episodes']} episodes, success rate {summary['success_rate']:.1%}, "
          f"takeovers/episode {summary['takeovers_per_episode']:.2f}, takeover s/episode "
          f"{summary['takeover_seconds_per_episode']:.2f} (episodes with a takeover: "
          f"{summary['episodes_with_takeover']}, {summary['takeover_seconds_per_takeover_episode']:.2f} s each); "
          f"reasons {summary['reasons']}; dataset at {summary['root']}")
    return 0


def cmd_evaluate(args) -> int:
    from lerobot_prefflow.rollout.evaluation import evaluate
    from lerobot_prefflow.sim import make_env

    if args.batch_size < 1:
        sys.exit(f"error: --batch-size must be at least 1 (got {args.batch_size})")
    if args.batch_size > 1 and (args.takeovers or args.scripted_policy_bias is not None):
        sys.exit("error: --batch-size > 1 runs a LeRobot policy without takeovers; drop --takeovers and "
                 "--scripted-policy-bias, or use --batch-size=1")
    envs = [make_env(args.task, args.split, args.image_size, args.episode_length)
            for _ in range(min(args.batch_size, args.episodes))]
    try:
        policy = _make_policy(args, envs[0])
        if len(envs) > 1:
            from lerobot_prefflow.rollout.evaluation import evaluate_batched
            from lerobot_prefflow.sim.seeds import episode_seeds

            res = evaluate_batched(policy, args.task, episode_seeds(args.purpose, args.episodes, args.seed_offset),
                                   envs)
        else:
            res = evaluate(policy, args.task, args.episodes, split=args.split, purpose=args.purpose,
                           seed_offset=args.seed_offset, takeovers=args.takeovers, env=envs[0])
    finally:
        for env in envs:
            env.close()
    print(json.dumps({k: v for k, v in res.items() if k not in ("seeds", "successes")}, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


def cmd_video(args) -> int:
    from lerobot_prefflow.rollout.recording import expert_video
    from lerobot_prefflow.sim.seeds import seed_purpose

    r = expert_video(args.task, args.seed, args.out, split=args.split, image_size=args.image_size,
                     episode_length=args.episode_length)
    try:
        purpose = seed_purpose(args.seed)
    except ValueError:
        purpose = "?"
    print(f"wrote {r['out']} ({r['frames']} frames, seed {args.seed} [{purpose}], success={r['success']}, "
          f"{r['steps']} steps)")
    return 0


def cmd_expert_eval(args) -> int:
    from lerobot_prefflow.rollout.evaluation import evaluate_expert

    tasks = TASKS if args.task == "all" else (args.task,)
    splits = SPLITS if args.split == "all" else (args.split,)
    rows = []
    for task in tasks:
        for split in splits:
            r = evaluate_expert(task, args.episodes, split=split, purpose=args.purpose, seed_offset=args.seed_offset)
            rows.append(r)
            print(f"{task:9s} {split:7s} success {r['success_rate']:.1%} ({args.episodes} seeds), "
                  f"mean {r['mean_steps']:.1f} steps, recoveries {r['recoveries']}, failed {r['failed_seeds']}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


def cmd_speed(args) -> int:
    from lerobot_prefflow.sim import make_env
    from lerobot_prefflow.sim.expert import ScriptedExpert

    env = make_env(args.task, "demo", args.image_size)
    base = env.unwrapped
    env.reset(seed=0)
    expert = ScriptedExpert(base.spec_task, seed=0)
    expert.reset(base.privileged_state())
    n, seed = 0, 0
    t0 = time.perf_counter()
    while n < args.steps:
        _, _, term, trunc, _ = env.step(expert.act(base.privileged_state()))
        n += 1
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
            expert.reset(base.privileged_state(), seed=seed)
    dt = time.perf_counter() - t0
    env.close()
    print(f"{args.task}: {n / dt:.0f} env steps/s ({n} steps incl. resets, cameras wrist+front+side at "
          f"{args.image_size}x{args.image_size}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}, one process)")
    return 0 if np.isfinite(n / dt) else 1


def cmd_montage(args) -> int:
    from PIL import Image, ImageDraw

    from lerobot_prefflow.rollout.dataset import CAMERAS
    from lerobot_prefflow.sim.env import PrefFlowInsertionEnv

    rows = []
    for task in TASKS:
        env = PrefFlowInsertionEnv(task=task, split=args.split, image_size=args.image_size)
        env.reset(seed=args.seed)
        px, py, pyaw = env.port_pose
        # pose the peg 4 mm above the port, slightly off, so both are visible
        env.reset(seed=args.seed, options={"start": [px + 0.002, py - 0.001, 0.004, pyaw + 0.05]})
        row = np.concatenate([env.render_camera(c) for c in CAMERAS], axis=1)
        env.close()
        img = Image.fromarray(row)
        ImageDraw.Draw(img).text((4, 4), f"{task}: wrist | front | side", fill=(255, 255, 255))
        rows.append(np.asarray(img))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="prefflow-sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demos", help="record scripted-expert demonstrations as a LeRobotDataset v3")
    _add_common(p, "demo")
    p.add_argument("--episodes", type=int, default=50, help="number of successful demos (default: 50)")
    _add_output(p)
    p.set_defaults(func=cmd_demos)

    p = sub.add_parser("takeovers", help="run a frozen policy with scripted takeovers; record the DAgger schema")
    _add_common(p, "deploy")
    p.add_argument("--episodes", type=int, default=50, help="number of episodes (default: 50)")
    p.add_argument("--require-takeover", action="store_true",
                   help="keep only episodes with at least one takeover")
    p.add_argument("--videos", default=None, help="also write one tiled mp4 per episode into this folder")
    _add_output(p)
    _add_policy(p, required=True)
    p.set_defaults(func=cmd_takeovers)

    p = sub.add_parser("evaluate", help="success rate of a policy in-process (one env, no recording)")
    _add_common(p, "deploy")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--purpose", default="evaluation", choices=("validation", "evaluation"),
                   help="seed range (default: evaluation)")
    p.add_argument("--takeovers", action="store_true", help="keep the takeover gate active")
    p.add_argument("--batch-size", type=int, default=1,
                   help="episodes stepped together with one batched policy call per chunk (default: 1); each "
                        "episode keeps its own noise seed, so the outcomes match --batch-size=1")
    p.add_argument("--json", default=None, help="also write the result here")
    _add_policy(p, required=True)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("video", help="expert rollout as an mp4 (three cameras tiled)")
    _add_common(p, "demo")
    p.set_defaults(image_size=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output .mp4 path")
    p.set_defaults(func=cmd_video)

    p = sub.add_parser("expert-eval", help="scripted-expert success rates (state only, fast)")
    p.add_argument("--task", default="all", choices=(*TASKS, "all"))
    p.add_argument("--split", default="all", choices=(*SPLITS, "all"))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--purpose", default="evaluation", choices=("demos", "takeovers", "validation", "evaluation"))
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_expert_eval)

    p = sub.add_parser("speed", help="measure env steps/s with three cameras in one process")
    p.add_argument("--task", default="usb", choices=TASKS)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=2000)
    p.set_defaults(func=cmd_speed)

    p = sub.add_parser("montage", help="PNG montage of the four tasks (README image)")
    p.add_argument("--out", default="docs/images/sim_tasks.png")
    p.add_argument("--split", default="demo", choices=SPLITS)
    p.add_argument("--image-size", type=int, default=160)
    p.add_argument("--seed", type=int, default=3)
    p.set_defaults(func=cmd_montage)
    return parser


def main(argv: list[str] | None = None) -> int:
    _quiet_encoders()
    args = build_parser().parse_args(argv)
    if args.command in ("demos", "takeovers", "evaluate", "video") and args.image_size < 16:
        sys.exit("error: --image-size must be >= 16")
    if getattr(args, "episodes", 1) < 1:
        sys.exit("error: --episodes must be >= 1")
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
