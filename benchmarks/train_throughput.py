"""Scorer training steps/s with the conditioning-feature cache vs without it (same batches, same machine).

A step is forward + backward (with the gradient penalties' double backward) + AdamW on preprocessed batches, so
data loading is excluded from both. Without the cache every step runs the frozen base's prefix pass.

    python benchmarks/train_throughput.py [--batch-size 32] [--steps 30] [--vlm-width 64 --vlm-depth 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from common import CAMERAS, peak_rss_mib, print_table


def run(policy, batches, steps: int) -> float:
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    for i in range(3):  # warm-up
        loss, _ = policy(batches[i % len(batches)])
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    start = time.perf_counter()
    for i in range(steps):
        loss, _ = policy(batches[i % len(batches)])
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--frames", type=int, default=128)
    parser.add_argument("--vlm-width", type=int, default=64)
    parser.add_argument("--vlm-depth", type=int, default=2)
    args = parser.parse_args()

    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefflow.data.synthetic import write_synthetic_pairs_dataset
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint
    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    work = Path(tempfile.mkdtemp(prefix="prefflow-throughput-"))
    base = write_pi05_small_checkpoint(work / "base", CAMERAS, 10, 4, vlm_width=args.vlm_width,
                                       vlm_depth=args.vlm_depth, vlm_mlp_dim=2 * args.vlm_width)
    write_synthetic_pairs_dataset(work / "pairs", camera_keys=tuple(CAMERAS), episodes=8,
                                  frames_per_episode=args.frames // 8)
    dataset = LeRobotDataset("local/pairs", root=work / "pairs")

    def policy_with(cache: bool):
        cfg = PrefflowConfig(base_path=str(base), device="cpu", push_to_hub=False, use_feature_cache=cache,
                             feature_cache_dir=str(work / "cache"),
                             output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
        policy = PrefflowPolicy(cfg, dataset_meta=dataset.meta if cache else None)
        return policy, make_prefflow_pre_post_processors(cfg)[0]

    plain, pre = policy_with(False)
    start = time.perf_counter()
    cached, _ = policy_with(True)
    build_s = time.perf_counter() - start
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    batches = [pre(b) for b, _ in zip(loader, range(4), strict=False)]
    cached.scorer.load_state_dict(plain.scorer.state_dict())
    without = run(plain, batches, args.steps)
    with_cache = run(cached, batches, args.steps)
    cache = cached._feature_cache
    print_table(f"Scorer training, batch {args.batch_size}, base pi05_small (VLM width {args.vlm_width}, depth "
                f"{args.vlm_depth}), {torch.get_num_threads()} threads",
                ["", "steps/s", "ratio"], [["without cache", without, 1.0], ["with cache", with_cache,
                                                                             with_cache / without]])
    print(f"\ncache build: {build_s:.1f} s for {len(dataset)} frames; {cache.bytes_per_frame / 1024:.1f} KiB/frame "
          f"({cache.meta['tokens']} tokens × {cache.meta['dim']} × float16); peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
