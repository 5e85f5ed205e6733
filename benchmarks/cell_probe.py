"""Can the scorer see the cell? Nearest-centroid decoding of the cell from the frozen conditioning.

    python benchmarks/cell_probe.py --policy.path=<prefflow scorer pretrained_model> --task usb \
        [--feature-source prefix_hidden_states|prefix_embeddings] [--seeds 15] [--flat]

Renders each of `--seeds` validation seeds in every cell of a multi-cell split (same poses, only the looks and
detector differ), encodes it with the scorer's frozen base, and mean-pools the conditioning tokens over the mask
(`--flat`: keeps every token). It prints the leave-one-out nearest-centroid accuracy of the cell (standardised
features; chance 1/cells) and the share of the features' variance between cells. When the cell is not decodable,
no scorer on these features can make its correction depend on the cell.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import add_sim_policy_args, check_sim_args, open_sim_policy, policy_observation  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy_cells", episodes=15)
    parser.add_argument("--feature-source", default=None, help="default: the scorer's own")
    parser.add_argument("--flat", action="store_true")
    args = parser.parse_args()
    check_sim_args(parser, args)

    import torch

    from lerobot_prefflow.backbones.pi05 import PI05Backbone
    from lerobot_prefflow.sim.seeds import episode_seeds

    env, adapter = open_sim_policy(args, inference_mode="base")
    source = args.feature_source or adapter.policy.config.feature_source
    backbone = PI05Backbone(adapter.policy.base, source)
    cells = env.unwrapped.split_spec.cell_names
    features, labels = [], []
    for seed in episode_seeds("validation", args.episodes, offset=100):
        for i, cell in enumerate(cells):
            obs, _ = env.reset(seed=seed, options={"cell": cell})
            with torch.inference_mode():
                encoded = backbone.encode(policy_observation(adapter, [obs], env.unwrapped.task_description))
            mask = encoded.mask[0].float()[:, None]
            tokens = encoded.tokens[0] * mask
            features.append((tokens.flatten() if args.flat else tokens.sum(0) / mask.sum()).numpy())
            labels.append(i)
    env.close()
    x, y = np.array(features), np.array(labels)
    z = (x - x.mean(0)) / (x.std(0) + 1e-6)
    correct = 0
    for k in range(len(z)):
        keep = np.arange(len(z)) != k
        centroids = np.stack([z[keep][y[keep] == i].mean(0) for i in range(len(cells))])
        correct += int(np.argmin(np.square(centroids - z[k]).sum(1)) == y[k])
    between = sum((y == i).sum() * np.square(x[y == i].mean(0) - x.mean(0)).sum() for i in range(len(cells)))
    print(f"{source}{' (every token)' if args.flat else ' (mean-pooled)'}, {len(z)} states: leave-one-out "
          f"nearest-centroid accuracy {correct / len(z):.3f} (chance {1 / len(cells):.2f}); between-cell share of "
          f"the variance {between / np.square(x - x.mean(0)).sum():.3f}")


if __name__ == "__main__":
    main()
