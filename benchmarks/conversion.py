"""Pair-conversion throughput: robot-chunk windows/s with batched sampling vs one window at a time.

Measures the converter's own sampler (`RobotChunkSampler`, as prefflow-pairs uses it) on frames of a recorded
dataset; dataset writing is excluded.

    python benchmarks/conversion.py [--windows 64] [--batch-size 16]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import CAMERAS, peak_rss_mib, print_table  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=16)
    args = parser.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefflow.data.robot_chunks import RobotChunkSampler
    from lerobot_prefflow.data.synthetic import write_synthetic_pairs_dataset
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    work = Path(tempfile.mkdtemp(prefix="prefflow-conv-"))
    base = write_pi05_small_checkpoint(work / "base", CAMERAS, 10, 4)
    write_synthetic_pairs_dataset(work / "frames", camera_keys=tuple(CAMERAS), episodes=4,
                                  frames_per_episode=args.windows // 4)
    dataset = LeRobotDataset("local/frames", root=work / "frames", return_uint8=True)
    items = [dataset[i] for i in range(args.windows)]
    sampler = RobotChunkSampler(str(base), device="cpu")
    seeds = list(range(args.windows))
    sampler.sample(items[:2], seeds[:2], 10, CAMERAS)  # warm-up

    start = time.perf_counter()
    one = [sampler.sample([it], [s], 10, CAMERAS) for it, s in zip(items, seeds, strict=True)]
    single_rate = args.windows / (time.perf_counter() - start)
    start = time.perf_counter()
    batched = [sampler.sample(items[i:i + args.batch_size], seeds[i:i + args.batch_size], 10, CAMERAS)
               for i in range(0, args.windows, args.batch_size)]
    batched_rate = args.windows / (time.perf_counter() - start)
    diff = float(np.abs(np.concatenate(one) - np.concatenate(batched)).max())
    print_table(f"Robot-chunk sampling, pi05_small, {args.windows} windows",
                ["", "windows/s", "ratio"], [["one at a time", single_rate, 1.0],
                                              [f"batched ({args.batch_size})", batched_rate,
                                               batched_rate / single_rate]])
    print(f"\nmax |batched − single| = {diff:.2e} (same seeds; float rounding of batched matmuls); "
          f"peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
