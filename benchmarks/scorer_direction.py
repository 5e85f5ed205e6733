"""Does the scorer's gradient point where the humans corrected? ∇F at the robot chunk vs (human − robot).

On (state, human chunk, robot chunk) pairs, in the base's normalised action coordinates over the K scored steps:
- the cosine between ∇_a F(s, robot) and (human − robot), over all K x A entries and per action dim;
- the mean of each: which way the humans moved the chunk, and which way guidance would move it.
A scorer that separates pairs (high pair accuracy) but whose gradient is not aligned with the correction pushes
the base somewhere else than the humans did.

    python benchmarks/scorer_direction.py --policy.path=<prefflow pretrained_model> --dataset.root=<pairs root> \
        [--pairs 256]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path, register_plugin  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True, type=existing_path)
    parser.add_argument("--dataset.root", dest="root", required=True, type=existing_path)
    parser.add_argument("--pairs", type=int, default=256, help="pairs to sample evenly from the dataset")
    parser.add_argument("--batch", type=int, default=32)
    args = parser.parse_args()

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_prefflow.data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, ROLE_PAIR
    from lerobot_prefflow.guidance import preference_gradient
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

    register_plugin()
    policy = PrefflowPolicy.from_pretrained(args.policy_path).eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    ds = LeRobotDataset("local/pairs", root=args.root)
    roles = np.asarray(ds.hf_dataset[ROLE]).reshape(-1)
    pair_rows = np.flatnonzero(roles == ROLE_PAIR)
    rows = pair_rows[np.linspace(0, len(pair_rows) - 1, min(args.pairs, len(pair_rows))).astype(int)]
    k = policy.config.scored_steps
    grads, deltas = [], []
    for start in range(0, len(rows), args.batch):
        items = [ds[int(i)] for i in rows[start:start + args.batch]]
        batch = {key: torch.stack([it[key] for it in items]) for key in items[0]
                 if isinstance(items[0][key], torch.Tensor)}
        batch["task"] = [it["task"] for it in items]
        batch = pre(batch)
        tokens, mask = policy.conditioning(batch)
        context = policy.scorer.project_context(tokens)
        robot = batch[ROBOT_CHUNK][:, :k].float()
        human = batch[HUMAN_CHUNK][:, :k].float()
        grads.append(preference_gradient(policy.scorer, context.detach(), mask, robot).detach())
        deltas.append(human - robot)
    g, d = torch.cat(grads), torch.cat(deltas)
    a = g.shape[-1]

    def cos(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.cosine_similarity(x.flatten(1), y.flatten(1), dim=1)

    print(f"{len(g)} pairs, K = {k}, normalised action units\n")
    print("| | all dims | " + " | ".join(f"dim {i}" for i in range(a)) + " |")
    print("|---|" + "---|" * (a + 1))
    per_dim = [cos(g[..., i], d[..., i]) for i in range(a)]
    print(f"| median cos(∇F, human − robot) | {cos(g, d).median():+.2f} | "
          + " | ".join(f"{c.median():+.2f}" for c in per_dim) + " |")
    print(f"| fraction of pairs with cos > 0 | {(cos(g, d) > 0).float().mean():.2f} | "
          + " | ".join(f"{(c > 0).float().mean():.2f}" for c in per_dim) + " |")
    print("| mean human − robot | | " + " | ".join(f"{d[..., i].mean():+.3f}" for i in range(a)) + " |")
    print("| mean ∇F | | " + " | ".join(f"{g[..., i].mean():+.3f}" for i in range(a)) + " |")
    print(f"| mean ‖∇F‖ | {g.flatten(1).norm(dim=1).mean():.3f} | | | | |"[: None])


if __name__ == "__main__":
    main()
