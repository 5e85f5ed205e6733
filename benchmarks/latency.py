"""Chunk latency of the frozen base, guided sampling and reranking, side by side (small pi05, CPU).

    python benchmarks/latency.py [--repeats 50] [--batch-sizes 1,4,16] [--threads 2]
"""

from __future__ import annotations

import argparse
import json

import torch

from common import peak_rss_mib, print_table, raw_batch, small_setup, timeit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--batch-sizes", default="1,4,16")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    _, policy, pre, _ = small_setup()
    rows, results = [], {}
    for bs in map(int, args.batch_sizes.split(",")):
        batch = pre(raw_batch(bs))
        timings = {}
        for mode in ("base", "guided", "rerank"):
            policy.config.inference_mode = mode

            def call():
                with torch.inference_mode():
                    policy.predict_action_chunk(batch)

            timings[mode] = timeit(call, args.repeats)
        base = timings["base"]["median_ms"]
        results[bs] = timings
        rows.append([bs, base, timings["guided"]["median_ms"], timings["rerank"]["median_ms"],
                     timings["guided"]["median_ms"] / base, timings["rerank"]["median_ms"] / base,
                     f"{timings['base']['p10_ms']:.1f}–{timings['base']['p90_ms']:.1f}",
                     f"{timings['guided']['p10_ms']:.1f}–{timings['guided']['p90_ms']:.1f}"])
    print_table(f"Chunk latency, pi05_small, {policy.backbone.num_inference_steps} flow steps, "
                f"{torch.get_num_threads()} threads, {args.repeats} runs after 3 warm-up (median ms)",
                ["batch", "base", "guided", "rerank 5", "guided/base", "rerank/base", "base p10–p90",
                 "guided p10–p90"], rows)
    print(f"\npeak RSS: {peak_rss_mib():.0f} MiB")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
