"""Two scorer trainings one after the other at the default thread count, against both at once at 1 thread each.

    python benchmarks/parallel_scorers.py --pairs <pairs dataset> --base <deployed base checkpoint> \
        [--steps 300] [--cache-dir <feature cache>] [--out /tmp/parallel_scorers]

Why `prefflow-bench` builds tasks in parallel processes by default: a scorer step is many small ops, which a
second thread barely speeds up. Each run is the benchmark's own `lerobot-train --policy.type=prefflow` call
(`experiments/pipeline.py`), so the times include lerobot-train's start-up.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import threading
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path, print_table  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=existing_path, required=True, help="a prefflow-pairs dataset folder")
    parser.add_argument("--base", type=existing_path, required=True,
                        help="the frozen base checkpoint (pretrained_model)")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--cache-dir", type=Path, default=None, help="conditioning-feature cache folder")
    parser.add_argument("--out", type=Path, default=Path("/tmp/parallel_scorers"))
    args = parser.parse_args()

    from lerobot_prefflow.experiments import pipeline

    policy_args = [f"--config_path={pipeline.SCORER_CONFIG}", f"--policy.base_path={args.base.resolve()}"]
    if args.cache_dir:
        policy_args.append(f"--policy.feature_cache_dir={args.cache_dir.resolve()}")

    def train(name: str, seed: int) -> float:
        out = args.out / name
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        start = time.perf_counter()
        pipeline.lerobot_train(out, args.pairs, args.steps, 32, policy_args, seed, "train")
        return time.perf_counter() - start

    train("warm_up", 0)  # builds the feature cache if missing, so that neither timed run pays for it
    start = time.perf_counter()
    sequential = [train("sequential_a", 1), train("sequential_b", 2)]
    sequential_wall = time.perf_counter() - start

    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by both lerobot-train processes
    parallel: dict[str, float] = {}
    threads = [threading.Thread(target=lambda n=n, s=s: parallel.__setitem__(n, train(n, s)))
               for n, s in (("parallel_a", 1), ("parallel_b", 2))]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    parallel_wall = time.perf_counter() - start

    print_table("Two scorer trainings", ["how", "run a (s)", "run b (s)", "wall (s)"], [
        ["one after the other, default threads", f"{sequential[0]:.1f}", f"{sequential[1]:.1f}",
         f"{sequential_wall:.1f}"],
        ["both at once, 1 thread each", f"{parallel['parallel_a']:.1f}", f"{parallel['parallel_b']:.1f}",
         f"{parallel_wall:.1f}"],
    ])
    print(f"speed-up of the pair: {sequential_wall / parallel_wall:.2f}x")


if __name__ == "__main__":
    main()
