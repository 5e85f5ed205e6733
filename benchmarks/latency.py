"""Chunk latency of the frozen base, guided sampling (eager and compiled ∇F) and reranking, side by side.

    python benchmarks/latency.py [--repeats 50] [--batch-sizes 1,4,16] [--threads 2] [--no-compile]

"guided+compile" is `guidance.compile=True`; its one-off compile happens in the warm-up and is reported apart.
"prefix" is the base's prefix pass alone (`PI05Backbone.encode`); "5× steps" is what reranking would cost if its
5 candidates' flow steps took 5 times the base's, i.e. (prefix + 5 · (base − prefix)) / base: the floor for
reranking once the CPU is saturated, since the prefix is shared but the candidates' arithmetic is not.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import peak_rss_mib, print_table, raw_batch, small_setup, timeit_interleaved  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--batch-sizes", default="1,4,16")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", default=None)
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled-guidance column")
    args = parser.parse_args()

    import torch

    from lerobot_prefflow.guidance_config import GuidanceConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    # One policy per sampling mode, each built with its config (the same base folder, the same seeded scorer).
    workdir, policy, pre, _ = small_setup()
    policies = {("base", False): small_setup(workdir, inference_mode="base")[1],
                ("guided", False): policy,
                ("rerank", False): small_setup(workdir, inference_mode="rerank")[1]}
    if not args.no_compile:
        policies[("guided", True)] = small_setup(workdir, guidance=GuidanceConfig(compile=True))[1]
    rows, results, compile_s = [], {}, {}
    for bs in map(int, args.batch_sizes.split(",")):
        batch = pre(raw_batch(bs))

        def encode():
            with torch.inference_mode():
                policy.backbone.encode(batch)

        modes = [("prefix", None, False), ("base", "base", False), ("guided", "guided", False),
                 ("rerank", "rerank", False)]
        if not args.no_compile:
            modes.append(("guided+compile", "guided", True))

        def call_for(mode, compiled):
            if mode is None:
                return encode

            def call():
                with torch.inference_mode():
                    policies[(mode, compiled)].predict_action_chunk(batch)

            return call

        calls = {name: call_for(mode, compiled) for name, mode, compiled in modes}
        if not args.no_compile:
            start = time.perf_counter()
            calls["guided+compile"]()  # compiles for this batch size
            compile_s[bs] = time.perf_counter() - start
        # Interleaved, in a shuffled order per round, so that a slow spell of this shared machine hits every mode
        # alike; the ratios come from the medians.
        timings = timeit_interleaved(calls, args.repeats)
        base = timings["base"]["median_ms"]
        prefix = timings["prefix"]["median_ms"]
        results[bs] = timings
        compiled_cells = ([timings["guided+compile"]["median_ms"], timings["guided+compile"]["median_ms"] / base]
                          if not args.no_compile else ["—", "—"])
        rows.append([bs, prefix, base, timings["guided"]["median_ms"], compiled_cells[0],
                     timings["rerank"]["median_ms"], timings["guided"]["median_ms"] / base, compiled_cells[1],
                     timings["rerank"]["median_ms"] / base, (prefix + 5 * (base - prefix)) / base,
                     f"{timings['base']['p10_ms']:.1f}–{timings['base']['p90_ms']:.1f}",
                     f"{timings['guided']['p10_ms']:.1f}–{timings['guided']['p90_ms']:.1f}"])
    print_table(f"Chunk latency, pi05_small, {policy.backbone.num_inference_steps} flow steps, "
                f"{torch.get_num_threads()} threads, {args.repeats} interleaved runs after 3 warm-up (median ms)",
                ["batch", "prefix", "base", "guided", "guided+compile", "rerank 5", "guided/base", "compiled/base",
                 "rerank/base", "5× steps", "base p10–p90", "guided p10–p90"], rows)
    if compile_s:
        print("\none-off compile of the guidance step (s): "
              + ", ".join(f"batch {b}: {s:.0f}" for b, s in compile_s.items()))
    print(f"\npeak RSS: {peak_rss_mib():.0f} MiB")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
