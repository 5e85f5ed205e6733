"""Soak test of guided inference: thousands of chunks in one process, watching memory, latency and finiteness.

    python benchmarks/soak.py [--chunks 10000] [--batch-sizes 1,10] [--modes guided,base] [--device cpu]
                              [--policy.path <scorer dir or Hub id>] [--base <base dir>] [--window 1000]
                              [--json docs/soak.json]

The policy is the shipped USB base (`lerobot_prefflow/shipped_bases/usb`) guided by a scorer: a trained one with
`--policy.path` (loaded with `load_scorer`, its processors included), or by default a small one trained here for
`--train-steps` steps on synthetic pairs (random images and states, robot chunks = the base's own samples, human
chunks offset from them), so that ∇F is that of a trained scorer, not of its initialisation.

For every (mode, batch size) it calls `predict_action_chunk` (what `select_action` and lerobot-rollout's RTC loop
call once per chunk) until `--chunks` action chunks have been sampled (a call at batch B samples B chunks), on a
pool of 64 observations (random images / states in the base's feature shapes, drawn once) with fresh noise each
call. Per window of `--window` chunks it records the p50 / p99 latency of a call, the process RSS
(/proc/self/status) and on CUDA the allocated and peak GPU memory, the chunks with a non-finite action, and the
guidance fallbacks: (sample, flow step) pairs whose ∇F was not finite and which followed the base's own velocity
(`GuidanceStats.non_finite_steps`), plus the capped ones (`clipped_steps`, with `--max-guidance-norm`).
`inference_mode=base` (the frozen base alone, no scorer) runs in the same process, on the same policy object, for
comparison. Pass criteria a reader can check in the table: flat RSS after the first window, no latency drift,
zero non-finite actions.

Writes `--json` (default docs/soak.json) and prints a markdown table. `--chunks 50` is a smoke run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

np = torch = None  # imported by _import_torch() once the arguments are parsed, so that `--help` loads no torch


def _import_torch() -> None:
    global np, torch
    if torch is None:
        import numpy
        import torch as torch_module

        np, torch = numpy, torch_module

REPO = Path(__file__).resolve().parents[1]
POOL = 64  # distinct observations, cycled


def rss_mib() -> float:
    """Resident set size now (not the peak), from /proc; the peak from getrusage where /proc is missing."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def gpu_mib(device: torch.device) -> dict:
    if device.type != "cuda":
        return {}
    return {"gpu_allocated_mib": torch.cuda.memory_allocated(device) / 2**20,
            "gpu_peak_mib": torch.cuda.max_memory_allocated(device) / 2**20}


def base_features(base: Path) -> tuple[list[str], dict[str, tuple], int]:
    config = json.loads((base / "config.json").read_text())
    cams = [k for k, v in config["input_features"].items() if v["type"] == "VISUAL"]
    shapes = {k: tuple(v["shape"]) for k, v in config["input_features"].items()}
    return cams, shapes, int(config["output_features"]["action"]["shape"][0])


def with_processor_artifacts(base: Path) -> Path:
    """`base`, or a temporary copy of it with the tokenizer folder its saved preprocessor names but lacks.

    LeRobot 0.7's pipeline refuses a `policy_preprocessor.json` whose step names an artifact folder that is not
    beside it (`Missing processor artifact 'tokenizer'`). pi05_small builds its tokenizer in code, so the folder can
    be written again from `build_prompt_tokenizer()`; the weights (and their fingerprint) are untouched."""
    import atexit
    import shutil
    import tempfile

    steps = json.loads((base / "policy_preprocessor.json").read_text()).get("steps", [])
    missing = sorted({name for step in steps for name in (step.get("artifacts") or {}).values()
                      if not (base / name).exists()})
    if not missing:
        return base
    if missing != ["tokenizer"] or json.loads((base / "config.json").read_text()).get("type") != "pi05_small":
        raise SystemExit(f"{base}: its preprocessor names artifact folder(s) {missing} that are not there.")
    from lerobot_prefflow.policies.pi05_small.tokenizer import build_prompt_tokenizer

    scratch = tempfile.mkdtemp(prefix="soak-base-")
    atexit.register(shutil.rmtree, scratch, True)
    copy = Path(scratch) / base.name
    shutil.copytree(base, copy)
    build_prompt_tokenizer().save_pretrained(copy / "tokenizer")
    print(f"soak: {base} lacks the `tokenizer` folder its policy_preprocessor.json names (LeRobot refuses to load "
          f"it); using a copy with pi05_small's code-built tokenizer saved there: {copy}", file=sys.stderr)
    return copy


def observation(shapes: dict, batch_size: int, generator: torch.Generator, task: str) -> dict:
    obs = {}
    for key, shape in shapes.items():
        if len(shape) == 3:  # an image in [0, 1], as lerobot-train's dataloader and the robot's processors give it
            obs[key] = torch.rand(batch_size, *shape, generator=generator)
        else:
            obs[key] = torch.rand(batch_size, *shape, generator=generator) * 2 - 1
    obs["task"] = [task] * batch_size
    return obs


def train_tiny_scorer(policy, pre, shapes: dict, action_dim: int, steps: int, seed: int, task: str) -> list[float]:
    """A few Adam steps of the PreferenceFlow loss on synthetic pairs: robot chunk = the base's own sample,
    human chunk = it + 0.3 (what a consistent correction looks like), half pairs, half anchors."""
    if steps <= 0:
        return []
    g = torch.Generator().manual_seed(seed)
    k = policy.config.scored_steps
    optimizer = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    losses = []
    policy.train()
    for step in range(steps):
        raw = observation(shapes, 8, g, task)
        raw["action"] = torch.rand(8, action_dim, generator=g) * 2 - 1
        with torch.no_grad():
            policy.config.inference_mode = "base"
            chunk = policy.predict_action_chunk(pre({key: (v.clone() if torch.is_tensor(v) else v)
                                                     for key, v in raw.items()}))[:, :k]
            policy.train()
        raw["observation.prefflow.robot_chunk"] = chunk.cpu()  # (normalised units, as good as raw for synthetic data)
        raw["observation.prefflow.human_chunk"] = chunk.cpu() + 0.3
        raw["observation.prefflow.role"] = torch.tensor([[1.0 if i % 2 == 0 else 2.0] for i in range(8)])
        raw["index"] = torch.arange(step * 8, step * 8 + 8)
        loss, _ = policy.forward(pre(raw))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    policy.eval()
    return losses


def build_policy(args, base: Path, action_dim: int, shapes: dict, task: str):
    device = args.device
    if args.policy_path:
        from lerobot_prefflow import load_scorer

        overrides = {"guidance": {"max_norm": args.max_norm}} if args.max_norm else {}
        policy, pre, _ = load_scorer(args.policy_path, base_path=str(args.base) if args.base else None,
                                     device=device, **overrides)
        return policy, pre, {"scorer": str(args.policy_path), "train_losses": None}
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_prefflow.guidance_config import GuidanceConfig
    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    torch.manual_seed(args.seed)
    config = PrefflowConfig(base_path=str(base), device=device, push_to_hub=False,
                            guidance=GuidanceConfig(max_norm=args.max_norm),
                            output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))})
    policy = PrefflowPolicy(config)
    pre, _ = make_prefflow_pre_post_processors(config)
    losses = train_tiny_scorer(policy, pre, shapes, action_dim, args.train_steps, args.seed, task)
    return policy, pre, {"scorer": f"trained here: {args.train_steps} steps on synthetic pairs (seed {args.seed})",
                         "train_losses": [round(x, 4) for x in losses[:1] + losses[-1:]]}


def soak(policy, batches: list[dict], mode: str, batch_size: int, chunks: int, window: int, device) -> dict:
    """One (mode, batch size) leg: `chunks` chunks from `batches` (preprocessed), recorded per `window` chunks."""
    _import_torch()
    policy.config.inference_mode = mode
    calls = math.ceil(chunks / batch_size)
    per_window = max(1, window // batch_size)  # calls per window
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for i in range(3):  # warm-up, not recorded
        policy.predict_action_chunk(batches[i % len(batches)])
    sync()
    policy.reset()  # the policy's own count of non-finite ∇F steps starts here, as the soak's does
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    windows, latencies = [], []
    rss_start = rss_mib()
    bad_chunks = fallbacks = capped = 0
    w_lat, w_bad, w_fallbacks, w_capped = [], 0, 0, 0
    for call in range(calls):
        batch = batches[call % len(batches)]
        start = time.perf_counter()
        chunk = policy.predict_action_chunk(batch)
        sync()
        elapsed = 1000 * (time.perf_counter() - start)
        finite = torch.isfinite(chunk).flatten(1).all(dim=1)
        n_bad = int((~finite).sum())
        stats = policy.last_guidance_stats if mode == "guided" else None
        n_fallback = int(stats.non_finite_steps) if stats is not None else 0
        n_capped = int(stats.clipped_steps) if stats is not None else 0
        w_lat.append(elapsed)
        w_bad, w_fallbacks, w_capped = w_bad + n_bad, w_fallbacks + n_fallback, w_capped + n_capped
        if len(w_lat) == per_window or call == calls - 1:
            windows.append({"chunks_done": min(chunks, (call + 1) * batch_size), "calls": len(w_lat),
                            "p50_ms": float(np.percentile(w_lat, 50)), "p99_ms": float(np.percentile(w_lat, 99)),
                            "rss_mib": rss_mib(), **gpu_mib(device), "non_finite_chunks": w_bad,
                            "guidance_fallback_steps": w_fallbacks, "capped_steps": w_capped})
            latencies += w_lat
            bad_chunks, fallbacks, capped = bad_chunks + w_bad, fallbacks + w_fallbacks, capped + w_capped
            w_lat, w_bad, w_fallbacks, w_capped = [], 0, 0, 0
    rss = [w["rss_mib"] for w in windows]
    return {
        "mode": mode, "batch_size": batch_size, "chunks": calls * batch_size, "calls": calls,
        "p50_ms": float(np.percentile(latencies, 50)), "p99_ms": float(np.percentile(latencies, 99)),
        "first_window_p50_ms": windows[0]["p50_ms"], "last_window_p50_ms": windows[-1]["p50_ms"],
        "rss_start_mib": rss_start, "rss_end_mib": rss[-1], "rss_max_mib": max(rss),
        "rss_growth_after_first_window_mib": rss[-1] - rss[0],
        **({"gpu_peak_mib": max(w["gpu_peak_mib"] for w in windows)} if device.type == "cuda" else {}),
        "non_finite_chunks": bad_chunks, "guidance_fallback_steps": fallbacks,
        "non_finite_steps_counted_by_policy": int(policy.non_finite_steps_this_episode), "capped_steps": capped,
        "windows": windows,
    }


def markdown(results: list[dict]) -> str:
    header = ["mode", "batch", "chunks", "p50 ms", "p99 ms", "p50 first → last window", "RSS MiB start → end (max)",
              "non-finite chunks", "guidance fallbacks", "capped steps"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in results:
        lines.append("| " + " | ".join([
            r["mode"], str(r["batch_size"]), f"{r['chunks']:,}", f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}",
            f"{r['first_window_p50_ms']:.1f} → {r['last_window_p50_ms']:.1f}",
            f"{r['rss_start_mib']:.0f} → {r['rss_end_mib']:.0f} ({r['rss_max_mib']:.0f})",
            str(r["non_finite_chunks"]), str(r["guidance_fallback_steps"]), str(r["capped_steps"])]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunks", type=int, default=10_000, help="action chunks per (mode, batch size)")
    parser.add_argument("--batch-sizes", default="1,10")
    parser.add_argument("--modes", default="guided,base", help="inference modes to soak, in this order")
    parser.add_argument("--window", type=int, default=1000, help="chunks per recorded window (default 1000)")
    parser.add_argument("--policy.path", dest="policy_path", default=None,
                        help="a trained scorer (folder or Hub id); default: train a small one here")
    parser.add_argument("--base", type=Path, default=None,
                        help="the base (default: the shipped USB base; with --policy.path: the scorer's own)")
    parser.add_argument("--train-steps", type=int, default=20, help="steps of the scorer trained here")
    parser.add_argument("--max-guidance-norm", dest="max_norm", type=float, default=None,
                        help="--policy.guidance.max_norm")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=str(REPO / "docs" / "soak.json"))
    args = parser.parse_args(argv)
    _import_torch()
    if args.threads:
        torch.set_num_threads(args.threads)

    import lerobot_policy_prefflow  # noqa: F401  (registers the plugin)
    from lerobot_prefflow.experiments.shipped_base import SHIPPED_ROOT
    from lerobot_prefflow.sim.tasks import get_task

    base = args.base or SHIPPED_ROOT / "usb"
    if args.policy_path and args.base is None:
        base = None  # the scorer's recorded base
    if base is not None:
        base = with_processor_artifacts(Path(base))
    task = get_task("usb").description
    shape_source = base if base is not None else Path(args.policy_path)
    _, shapes, action_dim = base_features(shape_source if (shape_source / "config.json").is_file() else SHIPPED_ROOT
                                          / "usb")
    t0 = time.perf_counter()
    policy, pre, scorer_info = build_policy(args, base, action_dim, shapes, task)
    device = torch.device(policy.config.device)
    if args.policy_path:  # the base's observation shapes, from the policy actually loaded
        from lerobot_prefflow.base import resolve_base

        _, shapes, _ = base_features(resolve_base(policy.config.base_path, policy.config.base_revision).path)
    setup_s = time.perf_counter() - t0
    print(f"soak: policy ready in {setup_s:.1f} s", file=sys.stderr, flush=True)
    g = torch.Generator().manual_seed(args.seed + 1)
    results = []
    for batch_size in map(int, args.batch_sizes.split(",")):
        t = time.perf_counter()
        batches = [pre(observation(shapes, batch_size, g, task))
                   for _ in range(min(POOL, math.ceil(args.chunks / batch_size)))]
        print(f"batch {batch_size}: {len(batches)} observations preprocessed in {time.perf_counter() - t:.1f} s",
              file=sys.stderr, flush=True)
        for mode in args.modes.split(","):
            t = time.perf_counter()
            res = soak(policy, batches, mode, batch_size, args.chunks, args.window, device)
            res["wall_s"] = time.perf_counter() - t
            results.append(res)
            print(f"{mode} batch {batch_size}: {res['chunks']} chunks in {res['wall_s']:.0f} s, p50 "
                  f"{res['p50_ms']:.1f} ms, RSS {res['rss_end_mib']:.0f} MiB", file=sys.stderr, flush=True)
    record = {
        "description": "benchmarks/soak.py: guided inference (and the base alone) on the shipped USB base",
        "command": "python benchmarks/soak.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "base": str(policy.config.base_path), "base_fingerprint": policy.config.base_fingerprint, **scorer_info,
        "guidance": {"weight": policy.config.guidance.weight, "max_norm": policy.config.guidance.max_norm},
        "device": str(device), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
        "machine": platform.machine(), "cpu_count": os.cpu_count(), "setup_s": round(setup_s, 1),
        "window_chunks": args.window, "results": results,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(record, indent=1))
    print(markdown(results))
    print(f"\n(window: {args.window} chunks; latency is per predict_action_chunk call; written to {args.json})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
