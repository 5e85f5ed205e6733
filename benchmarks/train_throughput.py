"""Scorer training steps/s with the conditioning-feature cache vs without it (same batches, same machine).

A step is `PrefflowPolicy.forward` + backward (with the gradient penalties' double backward) + AdamW on
preprocessed batches, so data loading is excluded from both. One policy is timed both ways: its batches carry the
dataset `index`, so `conditioning()` reads the cache; without the index the same policy runs the frozen base's
prefix pass, as it does when the cache is off.

    python benchmarks/train_throughput.py [--batch-size 32] [--steps 30] [--vlm-width 64 --vlm-depth 2]
    python benchmarks/train_throughput.py --real-size --batch-size 4 --frames 16 --steps 10 --uncached-steps 2

`--real-size` builds the base as `pi05_small` at pi05's real widths and depths (Gemma 2B prefix tower, Gemma 300M
expert, SigLIP so400m/14 at 224 px, 200 prompt tokens: 968 prefix tokens of width 2048) with random bfloat16
weights. Only the vocabulary is small, which the prefix pass does not feel; it needs ~18 GiB of RAM.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import CAMERAS, peak_rss_mib, print_table  # noqa: E402

# pi05's towers (LeRobot's `gemma_2b` / `gemma_300m` variants and PaliGemma's SigLIP so400m/14) as pi05_small fields.
REAL_PI05_SIZE = dict(vlm_width=2048, vlm_depth=18, vlm_mlp_dim=16384, head_dim=256, expert_width=1024,
                      expert_mlp_dim=4096, vision_width=1152, vision_depth=27, vision_mlp_dim=4304,
                      vision_num_heads=16, vision_patch_size=14, tokenizer_max_length=200, dtype="bfloat16")


def run(policy, batches, steps: int, warmup: int) -> float:
    import torch

    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
        loss, _ = policy(batches[i % len(batches)])
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--steps", type=int, default=30, help="timed steps with the cache")
    parser.add_argument("--uncached-steps", type=int, default=None, help="timed steps without it (default --steps)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed steps first (default 3; 1 at real size)")
    parser.add_argument("--frames", type=int, default=128)
    parser.add_argument("--vlm-width", type=int, default=64)
    parser.add_argument("--vlm-depth", type=int, default=2)
    parser.add_argument("--scorer-width", type=int, default=128)
    parser.add_argument("--real-size", action="store_true", help="the base at pi05's real size (see above)")
    args = parser.parse_args()

    import torch

    warmup = args.warmup if args.warmup is not None else (1 if args.real_size else 3)

    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefflow.data.synthetic import write_synthetic_pairs_dataset
    from lerobot_prefflow.feature_cache import ConditioningCache
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint
    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    work = Path(tempfile.mkdtemp(prefix="prefflow-throughput-"))
    if args.real_size:
        image_size, size, label = 224, REAL_PI05_SIZE, "pi05's real size (bf16)"
    else:
        image_size, label = 64, f"pi05_small (VLM width {args.vlm_width}, depth {args.vlm_depth})"
        size = dict(vlm_width=args.vlm_width, vlm_depth=args.vlm_depth, vlm_mlp_dim=2 * args.vlm_width)
    start = time.perf_counter()
    base = write_pi05_small_checkpoint(work / "base", CAMERAS, 10, 4, image_size=image_size, **size)
    write_s = time.perf_counter() - start
    gc.collect()  # the writer's copy of the base, before the policy loads its own
    write_synthetic_pairs_dataset(work / "pairs", camera_keys=tuple(CAMERAS), image_size=image_size, episodes=8,
                                  frames_per_episode=max(1, args.frames // 8))
    dataset = LeRobotDataset("local/pairs", root=work / "pairs")

    cfg = PrefflowConfig(base_path=str(base), device="cpu", push_to_hub=False, use_feature_cache=True,
                         feature_cache_dir=str(work / "cache"), scorer_width=args.scorer_width,
                         output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    start = time.perf_counter()
    policy = PrefflowPolicy(cfg, dataset_meta=dataset.meta)  # loads the base, builds the cache
    load_and_cache_s = time.perf_counter() - start
    pre = make_prefflow_pre_post_processors(cfg)[0]
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    cached_batches = [pre(b) for b, _ in zip(loader, range(4), strict=False)]
    plain_batches = [{k: v for k, v in b.items() if k != "index"} for b in cached_batches]
    initial = {k: v.clone() for k, v in policy.scorer.state_dict().items()}
    without = run(policy, plain_batches, args.uncached_steps or args.steps, warmup)
    policy.scorer.load_state_dict(initial)
    with_cache = run(policy, cached_batches, args.steps, warmup)
    (cache_dir,) = [d for d in (work / "cache").iterdir() if (d / "meta.json").is_file()]  # the one built here
    cache = ConditioningCache(cache_dir)
    print_table(f"Scorer training, batch {args.batch_size}, base {label}, scorer width {args.scorer_width}, "
                f"{torch.get_num_threads()} threads",
                ["", "steps/s", "s/step", "ratio"],
                [["without cache", f"{without:.4g}", f"{1 / without:.4g}", 1.0],
                 ["with cache", f"{with_cache:.4g}", f"{1 / with_cache:.4g}", with_cache / without]])
    print(f"\nbase written in {write_s:.0f} s; loaded + cache built in {load_and_cache_s:.1f} s for {len(dataset)} "
          f"frames; {cache.bytes_per_frame / 1024:.1f} KiB/frame ({cache.meta['tokens']} tokens × "
          f"{cache.meta['dim']} × {cache.meta['dtype']}); peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
