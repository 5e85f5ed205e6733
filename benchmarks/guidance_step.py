"""The cost of one flow step's guidance on its own (everything after the base's velocity), eager vs compiled.

    python benchmarks/guidance_step.py [--repeats 300] [--batch-sizes 1,4,16]

Times `guide_velocity` with eager autograd (`preference_gradient`) and `CompiledGuidance` (the same step as one
`torch.compile`d graph) on pi05_small's conditioning tokens, with the scorer's keys/values precomputed as the
sampler does once per chunk. The base's own velocity at the same batch is timed alongside for scale. Inside
whole chunks the scorer and the base take turns in the CPU caches, which this isolates away; `latency.py` times
whole chunks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import print_table, raw_batch, small_setup, timeit_interleaved  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--batch-sizes", default="1,4,16")
    args = parser.parse_args()

    import torch


    from lerobot_prefflow.guidance import CompiledGuidance, guide_velocity, preference_gradient

    _, policy, pre, _ = small_setup()
    backbone, scorer, k, a = policy.backbone, policy.scorer, policy.config.scored_steps, policy.backbone.action_dim
    compiled = CompiledGuidance(scorer)
    rows = []
    for bs in map(int, args.batch_sizes.split(",")):
        with torch.inference_mode():
            encoded = backbone.encode(pre(raw_batch(bs)))
            x_t = backbone.sample_noise(bs, torch.device("cpu"))
            t = torch.full((bs,), 0.6)
            v = backbone.velocity(encoded, x_t, t)
        with torch.no_grad():
            context = scorer.project_context(encoded.tokens.clone())
            keys_values = scorer.precompute_keys_values(context)
            mask = encoded.mask.clone()

        def eager():
            with torch.inference_mode():
                return guide_velocity(lambda clean: preference_gradient(scorer, context, mask, clean, keys_values),
                                      x_t, t, v, k, a, 1.0)

        def one_graph():
            with torch.inference_mode():
                return compiled(x_t, t, v, k, a, 1.0, None, context, mask, keys_values)

        def velocity():
            with torch.inference_mode():
                return backbone.velocity(encoded, x_t, t)

        torch.testing.assert_close(one_graph()[0], eager()[0], rtol=1e-4, atol=1e-6)  # also compiles this shape
        ms = timeit_interleaved({"eager": eager, "compiled": one_graph, "velocity": velocity}, args.repeats,
                                warmup=20)
        rows.append([bs, ms["velocity"]["median_ms"], ms["eager"]["median_ms"], ms["compiled"]["median_ms"],
                     ms["eager"]["median_ms"] / ms["compiled"]["median_ms"]])
    print_table(f"One flow step's guidance, pi05_small, scorer width {policy.config.scorer_width}, K = {k}, "
                f"{torch.get_num_threads()} threads, median ms of {args.repeats} interleaved runs",
                ["batch", "base velocity", "guidance, eager", "guidance, compiled", "eager / compiled"], rows)


if __name__ == "__main__":
    main()
