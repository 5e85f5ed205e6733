"""How much of one flow step's guided shift survives into pi05's final chunk (issue 19, "the mechanism").

At flow step i of T the guided sampler moves x by δ_i = (λ/T)·∇F(â0) more than pi05 would. Guiding step i alone
(a `custom` schedule with one non-zero weight) and comparing the finished chunk with pi05's own from the same noise
gives the shift Δ_i that is left at the end. The survival of step i is the projection ⟨Δ_i, δ_i⟩ / ‖δ_i‖² on the
scored part of the chunk (first K steps, real dims): 1 if the later steps keep the edit, 0 if the frozen velocity
field undoes it, > 1 if they amplify it. A one-step sampler has survival 1 by construction.

    python benchmarks/guidance_survival.py --policy.path=<prefflow scorer> --dataset.root=<its pairs dataset> \
        --flow-steps 3 10 --frames 64 --weight 1 --plot survival.png --json survival.json

Frames are taken evenly over the dataset (pairs and anchors alike: the states guidance sees in deployment and in
the demos); each frame's noise is seeded by its index, so every step's run sees the same noise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path, print_table, write_json  # noqa: E402

DIMS = ("x", "y", "z", "yaw")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True, type=existing_path,
                        help="a prefflow pretrained_model folder")
    parser.add_argument("--dataset.root", dest="dataset_root", required=True, type=existing_path,
                        help="a pairs dataset (observations)")
    parser.add_argument("--flow-steps", type=int, nargs="+", default=[3, 10])
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--weight", type=float, default=1.0, help="λ of the one guided step")
    parser.add_argument("--plot", default=None, help="write a PNG of survival per flow step")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import torch

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.common.flow_matching import euler_integrate
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_prefflow.guidance import Guidance, ScorerView, sample_guided_chunk
    from lerobot_prefflow.guidance_schedule import GuidanceSchedule
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

    policy = PrefflowPolicy.from_pretrained(args.policy_path)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    backbone, scorer, k = policy.backbone, policy.scorer, policy.config.scored_steps
    a = backbone.action_dim
    dataset = LeRobotDataset("local/survival", root=args.dataset_root, return_uint8=True)
    n = len(dataset)
    frames = sorted({round(i * (n - 1) / max(args.frames - 1, 1)) for i in range(min(args.frames, n))})

    rows, results = [], {}
    for num_steps in args.flow_steps:
        survival = [[] for _ in range(num_steps)]  # per step, per sample
        per_dim = [[] for _ in range(num_steps)]  # per step, per sample, (A,)
        for b0 in range(0, len(frames), args.batch_size):
            idx = frames[b0:b0 + args.batch_size]
            raw = torch.utils.data.default_collate([dataset[i] for i in idx])
            raw = {key: (v.float() / 255 if isinstance(v, torch.Tensor) and v.dtype == torch.uint8 else v)
                   for key, v in raw.items()}
            with torch.inference_mode():
                batch = pre(raw)
                encoded = backbone.encode(batch)
                noise = torch.stack([torch.randn(backbone.chunk_size, backbone.padded_action_dim,
                                                 generator=torch.Generator().manual_seed(i)) for i in idx])
                states = []

                def recording(x_t, t):
                    states.append((x_t.clone(), t.clone()))
                    return backbone.velocity(encoded, x_t, t)

                plain = euler_integrate(recording, noise.clone(), num_steps)
                view = ScorerView(scorer, encoded)
                for i, (x_i, t_i) in enumerate(states):
                    v_i = backbone.velocity(encoded, x_i, t_i)
                    clean = x_i[:, :k, :a] - t_i[:, None, None] * v_i[:, :k, :a]
                    delta = (args.weight / num_steps) * view.gradient(clean)  # the step's own extra move
                    one_hot = tuple(1.0 if j == i else 0.0 for j in range(num_steps))
                    guided = sample_guided_chunk(backbone, encoded, scorer,
                                                 Guidance(args.weight, k, GuidanceSchedule("custom",
                                                                                           step_weights=one_hot)),
                                                 noise=noise.clone(), num_steps=num_steps)
                    left = (guided - plain)[:, :k, :a]
                    ratio = (left * delta).flatten(1).sum(1) / delta.flatten(1).square().sum(1).clamp_min(1e-20)
                    survival[i] += ratio.tolist()
                    dim_ratio = (left * delta).sum(1) / delta.square().sum(1).clamp_min(1e-20)  # (B, A)
                    per_dim[i] += dim_ratio.tolist()
        mean = [float(np.mean(s)) for s in survival]
        median = [float(np.median(s)) for s in survival]
        dims = [np.mean(np.asarray(d), axis=0).tolist() for d in per_dim]
        results[num_steps] = {"mean": mean, "median": median, "per_dim_mean": dims, "frames": len(frames)}
        for i in range(num_steps):
            rows.append([num_steps, i, f"{1 - i / num_steps:.2f}", mean[i], median[i],
                         *[f"{v:.2f}" for v in dims[i][: len(DIMS)]]])
    print_table(f"Survival of one guided flow step's shift into the final chunk (λ {args.weight:g}, "
                f"{len(frames)} frames of {args.dataset_root})",
                ["flow steps", "step i", "t_i", "mean", "median", *DIMS[:a]], rows)
    if args.json:
        write_json(args.json, args, [{"flow_steps": s, **r} for s, r in results.items()])
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.2))
        for num_steps, r in results.items():
            ax.plot([1 - i / num_steps for i in range(num_steps)], r["mean"], marker="o", label=f"T = {num_steps}")
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("flow time t at the guided step (1 = noise)")
        ax.set_ylabel("survival of its shift")
        ax.invert_xaxis()
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=150)


if __name__ == "__main__":
    main()
