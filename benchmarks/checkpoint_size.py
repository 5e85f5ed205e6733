"""Scorer checkpoint size vs base checkpoint size, for pi05_small (measured files) and real pi05 (counted on the
meta device, no memory): the scorer must be ≤ 1 % of the base.

    python benchmarks/checkpoint_size.py
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import print_table, small_setup  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args()

    import torch
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

    from lerobot_prefflow.scorer import PreferenceScorer

    work, policy, _, _ = small_setup()
    out = Path(tempfile.mkdtemp())
    policy.save_pretrained(out)
    scorer_bytes = (out / "model.safetensors").stat().st_size
    base_bytes = (work / "base" / "model.safetensors").stat().st_size
    rows = [["pi05_small (files)", scorer_bytes / 2**20, base_bytes / 2**20, 100 * scorer_bytes / base_bytes]]

    with torch.device("meta"):
        real = PI05Pytorch(PI05Config(dtype="float32"))
        scorer = PreferenceScorer(conditioning_dim=2048, action_dim=32, scored_steps=10, width=256, num_heads=8)
    base_params = sum(p.numel() for p in real.parameters())
    scorer_params = sum(p.numel() for p in scorer.parameters())
    # base weights as published (bfloat16, 2 B/param) vs the scorer saved in float32 (4 B/param)
    rows.append(["pi05 (3 cams, width-256 scorer, counted)", scorer_params * 4 / 2**20, base_params * 2 / 2**20,
                 100 * scorer_params * 4 / (base_params * 2)])
    print_table("Checkpoint sizes", ["base", "scorer MiB", "base MiB", "scorer / base %"], rows)
    print(f"\nreal pi05: {base_params / 1e9:.2f} B parameters; scorer {scorer_params / 1e6:.2f} M parameters")


if __name__ == "__main__":
    main()
