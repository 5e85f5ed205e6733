"""Guided vs base chunk latency for pi05 at its real size (random weights, bfloat16), on a GPU or on the CPU.

    python benchmarks/real_pi05.py --repeats 30                 # on a GPU machine (the ≤ 1.10 target)
    python benchmarks/real_pi05.py --device cpu --repeats 5     # here: ~3 min to build, ~40 s per repeat

Builds LeRobot's `PI05Policy` from its default config (PaliGemma 2B + Gemma 300M expert, 3 cameras at 224 px,
200 prompt tokens) with random weights, wraps its `PI05Backbone`, and times `sample_guided_chunk` at λ = 0 (the
base) and λ = 1 with a width-256 scorer, plus reranking 5 candidates. Each timed call is one whole chunk: the
prefix pass and 10 flow steps. `--scaling-batch 16` also times a base chunk at batch 16: 16 × (batch-1 time) /
(batch-16 time) is the speed-up that batched robot-chunk sampling can give the pairs converter (target ≥ 5).
On CPU, bfloat16 matmuls need AMX or AVX-512-BF16 to be fast; building the model needs about 18 GiB of RAM
(pi05 is built in float32, then cast).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import add_timings, chunk_modes, elapsed_ms, print_and_save, timeit_interleaved  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="default: cuda when a GPU is visible, else cpu")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=None, help="untimed calls first (default 3 on GPU, 1 on CPU)")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--scaling-batch", type=int, default=0, help="also time a base chunk at this batch size")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import torch

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA GPU is visible. Use --device cpu, or run on a GPU machine.")
    warmup = args.warmup if args.warmup is not None else (3 if device.type == "cuda" else 1)

    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_prefflow.backbones.pi05 import PI05Backbone
    from lerobot_prefflow.guidance import Guidance, sample_guided_chunk
    from lerobot_prefflow.scorer import PreferenceScorer

    torch.manual_seed(0)
    cams = [f"observation.images.cam{i}" for i in range(3)]
    cfg = PI05Config(device=device.type, dtype="bfloat16",
                     input_features={**{c: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)) for c in cams},
                                     "observation.state": PolicyFeature(FeatureType.STATE, (8,))},
                     output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))})
    start = time.perf_counter()
    policy = PI05Policy(cfg).to(device).eval()
    build_s = time.perf_counter() - start
    backbone = PI05Backbone(policy)
    scorer = PreferenceScorer(backbone.conditioning_dim, 7, 10, width=256, num_heads=8).to(device)
    b = args.batch_size

    def make_batch(n: int) -> dict[str, torch.Tensor]:
        out = {c: torch.rand(n, 3, 224, 224, device=device) for c in cams}
        out["observation.language.tokens"] = torch.randint(0, 1000, (n, 200), device=device)
        out["observation.language.attention_mask"] = torch.ones(n, 200, dtype=torch.bool, device=device)
        return out

    batch = make_batch(b)

    def cuda_elapsed_ms(fn) -> float:
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        return start.elapsed_time(end)

    clock = cuda_elapsed_ms if device.type == "cuda" else elapsed_ms

    modes = chunk_modes(backbone, batch, scorer)
    # Interleaved in a shuffled order per round, so that a slow spell of a shared machine hits every mode.
    timings = timeit_interleaved(modes, args.repeats, warmup, clock=clock)
    with torch.inference_mode():
        prefix_tokens = int(backbone.encode(batch).tokens.shape[1])
    res = {"device": torch.cuda.get_device_name() if device.type == "cuda" else f"cpu ({torch.get_num_threads()} "
           "threads)", "batch": b, "repeats": args.repeats, "warmup": warmup, "build_s": build_s,
           "params_B": sum(p.numel() for p in policy.parameters()) / 1e9, "prefix_tokens": prefix_tokens}
    add_timings(res, timings)
    if args.scaling_batch:
        big = make_batch(args.scaling_batch)

        def big_chunk():
            with torch.inference_mode():
                sample_guided_chunk(backbone, backbone.encode(big), scorer, Guidance(0.0, 10))

        big_ms = timeit_interleaved({"big": big_chunk}, args.repeats, warmup, clock=clock)["big"]["median_ms"]
        res[f"base_batch{args.scaling_batch}_ms"] = big_ms
        res["batched_sampling_speedup"] = args.scaling_batch * res["base_ms"] / b / big_ms
    res["guided_over_base"] = res["guided_ms"] / res["base_ms"]
    res["rerank_over_base"] = res["rerank5_ms"] / res["base_ms"]
    if device.type == "cuda":
        res["peak_gpu_mem_GiB"] = torch.cuda.max_memory_allocated() / 2**30
    res["peak_rss_GiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print_and_save(res, args.json)


if __name__ == "__main__":
    main()
