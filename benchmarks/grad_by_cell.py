"""∇F at the first scored step across evaluation states, grouped by cell: does the scorer's correction follow the
state? (issue 20, item 3)

    python benchmarks/grad_by_cell.py --policy.path=<prefflow scorer pretrained_model> --task usb \
        --split deploy_cells --episodes 20 [--seeds validation] [--max-height 0.005] [--out docs/images/grad_by_cell_usb.png] [--json x.json]

Rolls the frozen base out (the scorer's checkpoint with `inference_mode=base`, so the states are the frozen
policy's) on the validation seeds (``--seeds``) of a multi-cell split. At every chunk boundary with the tip at most `--max-height`
above the board, it samples the base's chunk and takes ∇ₐF at its first scored step, and converts the step it asks
for, a ← a + ∇F, into the robot's units (mm, through the base's unnormaliser: the push per unit λ). Beside it the
needed correction: the true port in the detector frame minus that first action (privileged). The figure scatters
both per cell; the table gives, per cell, the mean push, the mean needed correction and their cosine, and overall
the share of the push's variance that the cell explains (a state-independent push has none).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (  # noqa: E402
    add_sim_policy_args,
    check_sim_args,
    env_actions,
    open_sim_policy,
    policy_observation,
)


def collect(env, adapter, seeds, max_height: float) -> list[dict]:
    import torch

    from lerobot_prefflow.guidance import ScorerView

    sim, policy = env.unwrapped, adapter.policy
    k, a = policy.config.scored_steps, policy.backbone.action_dim
    rows = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        generator = torch.Generator().manual_seed(seed)
        done = False
        while not done:
            observation = policy_observation(adapter, [obs], sim.task_description)  # as lerobot-eval preprocesses
            noise = torch.randn(adapter.noise_shape(), generator=generator)
            with torch.inference_mode():
                chunk = policy.predict_action_chunk(observation, noise=noise)  # (1, H, A), normalised
            height = -sim.port_errors()["insertion_depth"]
            if height <= max_height:
                encoded = policy.backbone.encode(observation)
                grad = ScorerView(policy.scorer, encoded).gradient(chunk[:, :k, :a].clone())[:, 0]
                first = chunk[:, 0]
                with torch.inference_mode():
                    moved = adapter.postprocessor(first + grad) - adapter.postprocessor(first)
                    action0 = adapter.postprocessor(first)[0].numpy()
                needed = sim.true_port_in_frame() - action0
                rows.append({"seed": seed, "cell": sim.cell, "height": float(height),
                             "grad_norm": float(grad.norm()), "push": moved[0].numpy().tolist(),
                             "needed": needed.tolist()})
            for action in env_actions(adapter, chunk[0, : policy.config.n_action_steps]):  # steps as a batch
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    done = True
                    break
    return rows


def summarise(rows: list[dict], cells: tuple[str, ...]) -> dict:
    push = np.array([r["push"][:2] for r in rows])
    per_cell, explained = {}, 0.0
    for c in cells:
        sel = [i for i, r in enumerate(rows) if r["cell"] == c]
        if not sel:
            continue
        mp, mn = push[sel].mean(0), np.array([rows[i]["needed"][:2] for i in sel]).mean(0)
        cos = float(mp @ mn / max(np.linalg.norm(mp) * np.linalg.norm(mn), 1e-12))
        per_cell[c] = {"states": len(sel), "mean_push_mm": (1e3 * mp).tolist(), "mean_needed_mm": (1e3 * mn).tolist(),
                       "cosine": cos}
        explained += len(sel) * float(np.square(mp - push.mean(0)).sum())
    total = float(np.square(push - push.mean(0)).sum())
    return {"per_cell": per_cell, "between_cell_share": explained / total if total > 0 else None,
            "states": len(rows)}


def plot(rows: list[dict], cells: tuple[str, ...], path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"amber": "#e69500", "teal": "#0f9a9a", "violet": "#8a2bd6", "olive": "#6b8e23"}
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 4.0))
    for ax, key, name in ((axes[0], "push", "∇F at the first scored step (mm per unit λ)"),
                          (axes[1], "needed", "needed correction: true port − first action (mm)")):
        for c in cells:
            pts = 1e3 * np.array([r[key][:2] for r in rows if r["cell"] == c]).reshape(-1, 2)
            if len(pts):
                ax.scatter(pts[:, 0], pts[:, 1], s=10, alpha=0.5, color=colours.get(c), label=c)
                ax.scatter(*pts.mean(0), s=120, marker="*", color=colours.get(c), edgecolor="k")
        ax.axhline(0, color="0.7", lw=0.5)
        ax.axvline(0, color="0.7", lw=0.5)
        ax.set_xlabel("x (mm, detector frame)")
        ax.set_ylabel("y (mm)")
        ax.set_title(name, fontsize=9)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sim_policy_args(parser, split="deploy_cells", episodes=20)
    parser.add_argument("--max-height", type=float, default=0.005, help="states at most this high (m); default 5 mm")
    parser.add_argument("--seeds", default="validation", choices=("validation", "evaluation"),
                        help="whose seeds the frozen base rolls out on (default: validation; a diagnostic, so the "
                             "final evaluation range is never offered)")
    parser.add_argument("--out", default="grad_by_cell.png")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    check_sim_args(parser, args)

    import torch

    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig  # torch: after --help
    from lerobot_prefflow.sim.seeds import episode_seeds

    torch.set_num_threads(1)
    env, adapter = open_sim_policy(args, inference_mode="base")
    if not isinstance(adapter.policy.config, PrefflowConfig):
        parser.error("--policy.path must be a prefflow scorer checkpoint (its base rolls out, its scorer is read)")
    cells = env.unwrapped.split_spec.cell_names
    if not cells:
        parser.error(f"--split {args.split} has no cells; use a multi-cell split (deploy_cells)")
    rows = collect(env, adapter, episode_seeds(args.seeds, args.episodes), args.max_height)
    env.close()
    summary = summarise(rows, cells)
    plot(rows, cells, args.out, f"{args.task}, {args.split}: {summary['states']} states ≤ "
                                f"{1e3 * args.max_height:g} mm above the board")
    print(f"| cell | states | mean push x, y (mm / λ) | mean needed x, y (mm) | cosine |\n|---|---|---|---|---|")
    for c, s in summary["per_cell"].items():
        print(f"| {c} | {s['states']} | {s['mean_push_mm'][0]:+.3f}, {s['mean_push_mm'][1]:+.3f} | "
              f"{s['mean_needed_mm'][0]:+.3f}, {s['mean_needed_mm'][1]:+.3f} | {s['cosine']:+.2f} |")
    print(f"\nshare of the push's x/y variance between cells: {summary['between_cell_share']}; figure: {args.out}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "summary": summary, "rows": rows}, f, indent=2, default=str)


if __name__ == "__main__":
    main()
