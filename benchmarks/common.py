"""What the benchmarks share: a small pi05 base and a prefflow policy on it, timing helpers, the sim rollout's
arguments and the public pieces of `LeRobotPolicyAdapter`'s observation and action path.

Importing this module is cheap (no torch, no LeRobot), so that every script's `--help` is instant; the helpers
import what they need when called. Scripts import it as `benchmarks.common`; a script run as a file
(`python benchmarks/<script>.py`) first puts the repository root on `sys.path`, so both that and
`python -m benchmarks.<script>` work from the repository root.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import statistics
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
CAMERAS = ["observation.images.wrist", "observation.images.front", "observation.images.side"]


def register_plugin() -> None:
    """Register prefflow's policies, processors and the sim env with LeRobot (as its plugin discovery does)."""
    import lerobot_policy_prefflow  # noqa: F401


def small_setup(workdir: Path | None = None, **policy_overrides):
    """A pi05_small base like the benchmark's (3 cameras at 64 px, state 10, action 4) and a prefflow policy."""
    import tempfile

    import torch
    from lerobot.configs import FeatureType, PolicyFeature

    register_plugin()
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint
    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    workdir = Path(workdir or tempfile.mkdtemp(prefix="prefflow-bench-"))
    base = workdir / "base"
    if not (base / "model.safetensors").exists():
        write_pi05_small_checkpoint(base, CAMERAS, 10, 4)
    torch.manual_seed(0)  # the same scorer weights for every policy built here
    config = PrefflowConfig(base_path=str(base), device="cpu", push_to_hub=False,
                            output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))}, **policy_overrides)
    policy = PrefflowPolicy(config)
    pre, post = make_prefflow_pre_post_processors(config)
    return workdir, policy, pre, post


def raw_batch(batch_size: int, seed: int = 0) -> dict:
    import torch

    g = torch.Generator().manual_seed(seed)
    batch = {cam: torch.rand(batch_size, 3, 64, 64, generator=g) for cam in CAMERAS}
    batch["observation.state"] = torch.rand(batch_size, 10, generator=g) * 2 - 1
    batch["action"] = torch.rand(batch_size, 4, generator=g) * 2 - 1
    batch["task"] = ["insert the usb connector into the port"] * batch_size
    robot = torch.rand(batch_size, 10, 4, generator=g) - 0.5
    batch["observation.prefflow.robot_chunk"] = robot
    batch["observation.prefflow.human_chunk"] = robot + 0.3
    batch["observation.prefflow.role"] = torch.tensor([[1.0 if i % 2 == 0 else 2.0] for i in range(batch_size)])
    batch["index"] = torch.arange(batch_size)
    return batch


def _summary(samples: list[float]) -> dict:
    import numpy as np

    return {"median_ms": statistics.median(samples), "p10_ms": float(np.percentile(samples, 10)),
            "p90_ms": float(np.percentile(samples, 90))}


def timeit(fn, repeats: int, warmup: int = 3) -> dict:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(1000 * (time.perf_counter() - start))
    return {**_summary(samples), "repeats": repeats}


def elapsed_ms(fn) -> float:
    """Wall-clock milliseconds of one call of `fn`."""
    start = time.perf_counter()
    fn()
    return 1000 * (time.perf_counter() - start)


def timeit_interleaved(calls: dict, repeats: int, warmup: int = 3, clock=elapsed_ms) -> dict:
    """`timeit` for several functions at once: each round runs every function once, in a fresh random order, so
    that they share the machine's slow spells and none always runs right after the same (cache-evicting) one.
    `clock(fn)` times one call (for example with CUDA events)."""
    for fn in calls.values():
        for _ in range(warmup):
            fn()
    samples = {name: [] for name in calls}
    order, rng = list(calls), random.Random(0)
    for _ in range(repeats):
        rng.shuffle(order)
        for name in order:
            samples[name].append(clock(calls[name]))
    return {name: {**_summary(s), "min_ms": min(s), "max_ms": max(s), "repeats": repeats}
            for name, s in samples.items()}


def chunk_modes(backbone, batch: dict, scorer, k: int = 10) -> dict:
    """The timed calls of the real-size latency benchmarks, each one whole chunk (prefix pass + flow steps):
    `base` (λ = 0, the base's own sampler), `guided` (λ = 1) and `rerank5` (5 candidates)."""
    import torch

    from lerobot_prefflow.guidance import Guidance, rerank_chunks, sample_guided_chunk

    def chunk(lam: float):
        with torch.inference_mode():
            sample_guided_chunk(backbone, backbone.encode(batch), scorer, Guidance(lam, k))

    def rerank():
        with torch.inference_mode():
            rerank_chunks(backbone, backbone.encode(batch), scorer, 5, k)

    return {"base": lambda: chunk(0.0), "guided": lambda: chunk(1.0), "rerank5": rerank}


def add_timings(res: dict, timings: dict) -> dict:
    """`timeit_interleaved`'s medians and ranges into a result row: `<name>_ms`, `<name>_ms_min_max`."""
    for name, t in timings.items():
        res[f"{name}_ms"] = t["median_ms"]
        res[f"{name}_ms_min_max"] = [t["min_ms"], t["max_ms"]]
    return res


def print_and_save(res: dict, path: str | None) -> None:
    """A result row printed as JSON, and written to `path` when one is given."""
    print(json.dumps(res, indent=2))
    if path:
        with open(path, "w") as fh:
            json.dump(res, fh, indent=2)


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def print_table(title: str, header: list[str], rows: list[list]) -> None:
    print(f"\n{title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(f"{x:.2f}" if isinstance(x, float) else str(x) for x in row) + " |")


def existing_path(value: str) -> Path:
    """An argparse `type` for a local checkpoint or dataset: a missing one is refused while parsing, naming it,
    instead of failing deep inside LeRobot's loaders after torch has been imported. (Scripts that write their
    arguments into a JSON pass `default=str`.)"""
    path = Path(value).expanduser()
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{value}: no such file or folder")
    return path


# ------------------------------------------------------------------ frozen policies in the simulated env
def add_sim_policy_args(parser, split: str, episodes: int) -> None:
    """The arguments of the scripts that roll a frozen LeRobot policy out in the simulated insertion env."""
    parser.add_argument("--policy.path", dest="policy_path", required=True, type=existing_path)
    parser.add_argument("--task", default="usb", help="a task of lerobot_prefflow.sim.tasks.TASKS (default: usb)")
    parser.add_argument("--split", default=split,
                        help=f"a split of lerobot_prefflow.sim.tasks.SPLITS (default: {split})")
    parser.add_argument("--episodes", type=int, default=episodes, help=f"validation episodes (default: {episodes})")
    parser.add_argument("--episode-length", type=int, default=300)
    parser.add_argument("--flow-steps", type=int, default=None,
                        help="override the policy's num_inference_steps (prefflow-bench deploys with 1)")


def check_sim_args(parser, args) -> None:
    """`add_sim_policy_args`' task and split against the simulator's (after parsing, so `--help` stays cheap)."""
    from lerobot_prefflow.sim.tasks import SPLITS, TASKS

    if args.task not in TASKS:
        parser.error(f"--task {args.task!r}: use one of {', '.join(TASKS)}")
    if args.split not in SPLITS:
        parser.error(f"--split {args.split!r}: use one of {', '.join(SPLITS)}")


def sim_policy(args, **overrides):
    """The policy of `add_sim_policy_args`' arguments, run as lerobot-eval runs it, with config `overrides`
    (`--flow-steps` sets `num_inference_steps` unless an override does)."""
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for

    if args.flow_steps is not None:
        overrides.setdefault("num_inference_steps", args.flow_steps)
    return LeRobotPolicyAdapter(args.policy_path, env_config_for(args.task, args.split, 64, args.episode_length),
                                overrides=overrides)


def open_sim_policy(args, **overrides):
    """(env, policy) for `add_sim_policy_args`' arguments; see `sim_policy`."""
    from lerobot_prefflow.sim import make_env

    return make_env(args.task, args.split, 64, args.episode_length), sim_policy(args, **overrides)


def policy_observation(adapter, observations: list[dict], task: str) -> dict:
    """Env observations → the policy's preprocessed batch, through the adapter's public processors, as
    lerobot-eval (and `LeRobotPolicyAdapter.act_chunks`) preprocess them."""
    import numpy as np
    from lerobot.envs import preprocess_observation

    batch = {"agent_pos": np.stack([np.asarray(o["agent_pos"]) for o in observations])}
    if "pixels" in observations[0]:
        batch["pixels"] = {k: np.stack([np.asarray(o["pixels"][k]) for o in observations])
                           for k in observations[0]["pixels"]}
    observation = preprocess_observation(batch)
    observation["task"] = [task] * len(observations)
    return adapter.preprocessor(adapter.env_preprocessor(observation))


def env_actions(adapter, action):
    """A normalised (B, A) policy action → the (B, 4) env actions, through the adapter's public postprocessors."""
    from lerobot.utils.constants import ACTION

    action = adapter.env_postprocessor({ACTION: adapter.postprocessor(action)})[ACTION]
    return action.to("cpu").numpy().reshape(action.shape[0], -1)


def write_json(path: str, args, rows: list) -> None:
    """A benchmark's rows with the arguments that made them."""
    with open(path, "w") as f:
        json.dump({"args": vars(args), "rows": rows}, f, indent=2, default=str)


def success_row(successes, **fields) -> dict:
    """A table row of per-episode successes: the count, the episodes, the 95 % Wilson interval and `fields`."""
    from lerobot_prefflow.experiments.stats import wilson_interval

    wins, n = int(sum(successes)), len(successes)
    return {**fields, "successes": wins, "episodes": n, "wilson95": list(wilson_interval(wins, n)),
            "per_seed": [bool(s) for s in successes]}


def success_cell(row: dict) -> str:
    """`k/n | [lo, hi] %`: a success row's two markdown cells."""
    lo, hi = row["wilson95"]
    return f"{row['successes']}/{row['episodes']} | [{100 * lo:.0f}, {100 * hi:.0f}] %"
