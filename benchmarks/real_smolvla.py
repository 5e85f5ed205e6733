"""Guided vs base chunk latency for SmolVLA at its real size (random weights, float32), on this CPU.

    python benchmarks/real_smolvla.py --repeats 5        # ~10 s to build, 1.9 GiB

LeRobot's SmolVLA reads its VLM's config from the Hub (`HuggingFaceTB/SmolVLM2-500M-Video-Instruct`); offline,
the same VLM is described in code (`SMOLVLM2_500M`, the published sizes: SmolLM2 text tower 960 wide, 15 heads
/ 5 KV heads of 64, MLP 2560, vocabulary 49 280; SigLIP-B/16 vision tower at 512 px, pixel shuffle 4 → 64
tokens per image) and written as a local VLM folder by `smolvla_small`'s config. Everything else is
`SmolVLAConfig`'s default: the first 16 VLM layers, an expert 0.75× as wide, cross-attention every other layer,
chunk 50, 10 flow steps. `params_M` is printed to compare with lerobot/smolvla_base (450.0 M parameters).
The observation is `--cameras` images at 512 px, 48 prompt tokens and the state. Each timed call is one whole
chunk (prefix pass + 10 flow steps) through `SmolVLABackbone`: λ = 0 (the base's own sampler, bit for bit), λ = 1
with a width-256 scorer, and reranking 5 candidates; `prefix` is the prefix pass alone and `steps_*` the 10 flow
steps alone on one encoding (λ = 0 and 1), which isolates what guidance adds.

    python benchmarks/real_smolvla.py --repeats 3 --clock cpu   # on a shared machine: CPU time of this process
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

SMOLVLM2_500M = dict(vlm_width=960, vlm_depth=32, vlm_mlp_dim=2560, vlm_heads=15, vlm_kv_heads=5, head_dim=64,
                     vision_width=768, vision_depth=12, vision_mlp_dim=3072, vision_heads=12, vision_patch_size=16,
                     pixel_shuffle=4, vocab_size=49_280, resize_imgs_with_padding=(512, 512), num_vlm_layers=16,
                     expert_width_multiplier=0.75)


def cpu_ms(fn) -> float:
    """CPU milliseconds this process spent in one call of `fn` (all its threads)."""
    start = time.process_time()
    fn()
    return 1000 * (time.process_time() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="cpu: this process's CPU time (time.process_time), less sensitive to other jobs on a "
                             "shared machine than wall time")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import torch


    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_prefflow.backbones.smolvla import SmolVLABackbone
    from lerobot_prefflow.guidance import Guidance, sample_guided_chunk
    from lerobot_prefflow.policies.smolvla_small.configuration_smolvla_small import SmolVLASmallConfig
    from lerobot_prefflow.policies.smolvla_small.modeling_smolvla_small import SmolVLASmallPolicy
    from lerobot_prefflow.scorer import PreferenceScorer

    torch.manual_seed(0)
    cams = [f"observation.images.cam{i}" for i in range(args.cameras)]
    features = {c: PolicyFeature(FeatureType.VISUAL, (3, 512, 512)) for c in cams}
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (6,))
    cfg = SmolVLASmallConfig(device="cpu", input_features=features,
                             output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))},
                             optimizer_lr=1e-4, **SMOLVLM2_500M)
    start = time.perf_counter()
    policy = SmolVLASmallPolicy(cfg).eval()
    build_s = time.perf_counter() - start
    backbone = SmolVLABackbone(policy)
    scorer = PreferenceScorer(backbone.conditioning_dim, 6, 10, width=256, num_heads=8)
    batch = {c: torch.rand(1, 3, 512, 512) for c in cams}
    batch["observation.state"] = torch.randn(1, 6)
    batch["observation.language.tokens"] = torch.randint(0, 1000, (1, 48))
    batch["observation.language.attention_mask"] = torch.ones(1, 48, dtype=torch.bool)

    def prefix():
        with torch.inference_mode():
            backbone.encode(batch)

    with torch.inference_mode():
        encoded = backbone.encode(batch)

    def steps(lam: float):  # the 10 flow steps alone, on one encoding: guidance's own cost
        with torch.inference_mode():
            sample_guided_chunk(backbone, encoded, scorer, Guidance(lam, 10))

    modes = {**chunk_modes(backbone, batch, scorer), "prefix": prefix, "steps_base": lambda: steps(0.0),
             "steps_guided": lambda: steps(1.0)}
    clock = cpu_ms if args.clock == "cpu" else elapsed_ms
    timings = timeit_interleaved(modes, args.repeats, args.warmup, clock=clock)  # shuffled order each round
    with torch.inference_mode():
        prefix_tokens = int(backbone.encode(batch).tokens.shape[1])
    res = {"device": f"cpu ({torch.get_num_threads()} threads)", "repeats": args.repeats, "warmup": args.warmup,
           "build_s": build_s, "params_M": sum(p.numel() for p in policy.parameters()) / 1e6,
           "prefix_tokens": prefix_tokens, "cameras": args.cameras}
    add_timings(res, timings)
    res["clock"] = args.clock
    res["guided_over_base"] = res["guided_ms"] / res["base_ms"]
    res["steps_guided_over_base"] = res["steps_guided_ms"] / res["steps_base_ms"]
    res["rerank_over_base"] = res["rerank5_ms"] / res["base_ms"]
    res["peak_rss_GiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print_and_save(res, args.json)


if __name__ == "__main__":
    main()
