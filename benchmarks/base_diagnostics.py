"""Why a frozen sim base fails: does it read its state, and how well does it fit its own demos?

    python benchmarks/base_diagnostics.py --policy.path=<pretrained_model> --dataset.root=<demos root>

Prints two tables:
1. Sensitivity (validation seed 200003, demo split, fixed noise): how far the sampled chunk moves when one state
   entry is changed, or when the camera images are blacked out. The state and actions are in the port detector's
   frame (sim v3), where the demos converge on the origin: near the port the last action should barely move.
2. Fit on training frames: the one-step clean estimate â0 = x_t − t·v on the straight path from a noise sample to
   the recorded chunk (what the loss trains), and full Euler sampling from the same noise with 1–20 steps, as mean
   |error| in normalised action units over the first 10 steps.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path, policy_observation, register_plugin  # noqa: E402


def _mm(x: np.ndarray) -> str:
    return "(" + ", ".join(f"{1e3 * v:+.1f}" for v in x) + ")"


def sensitivity(policy_path: str) -> None:
    import torch

    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim import make_env

    env = make_env("usb", "demo", 64, 300)
    adapter = LeRobotPolicyAdapter(policy_path, env_config_for("usb", "demo", 64, 300))
    obs, _ = env.reset(seed=200003)

    def chunk(state, pixels) -> np.ndarray:
        observation = policy_observation(adapter, [{"agent_pos": state, "pixels": pixels}], env.unwrapped.task)
        torch.manual_seed(0)
        with torch.no_grad():
            return adapter.postprocessor(adapter.policy.predict_action_chunk(observation))[0].numpy()

    state0 = obs["agent_pos"].copy()
    reference = chunk(state0, obs["pixels"])
    print("| change | first action moves (x, y, z mm) | last action moves (x, y, z mm) |\n|---|---|---|")
    # The state is in the detector frame (sim v3): a tip x of +2 mm means 2 mm off the detected port.
    cases = [("tip x +2 mm", 0, 0.002), ("tip y −2 mm", 1, -0.002), ("tip z −10 mm", 2, -0.01)]
    for name, index, delta in cases:
        state = state0.copy()
        state[index] += delta
        moved = chunk(state, obs["pixels"]) - reference
        print(f"| {name} | {_mm(moved[0, :3])} | {_mm(moved[-1, :3])} |")
    moved = chunk(state0, {k: np.zeros_like(v) for k, v in obs["pixels"].items()}) - reference
    print(f"| black images | {_mm(moved[0, :3])} | {_mm(moved[-1, :3])} |")
    env.close()


def fit(policy_path: str, dataset_root: str) -> None:
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_prefflow.backbones.pi05 import PI05Backbone

    cfg = PreTrainedConfig.from_pretrained(policy_path)
    policy = get_policy_class(cfg.type).from_pretrained(policy_path).eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=policy_path)
    fps = 30  # the sim's control rate
    ds = LeRobotDataset("local/diagnostics", root=dataset_root,
                        delta_timestamps={"action": [i / fps for i in range(cfg.chunk_size)]})
    indices = np.linspace(0, len(ds) - 1, 16).astype(int).tolist()
    items = [ds[i] for i in indices]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
    batch["task"] = [it["task"] for it in items]
    batch = pre(batch)
    backbone = PI05Backbone(policy)
    encoded = backbone.encode(batch)
    n, a = len(indices), batch["action"].shape[-1]
    target = torch.zeros(n, cfg.chunk_size, cfg.max_action_dim)
    target[:, :, :a] = batch["action"]
    noise = torch.randn(target.shape, generator=torch.Generator().manual_seed(0))

    def err(x: torch.Tensor) -> float:
        return float((x[:, :10, :a] - target[:, :10, :a]).abs().mean())

    print("\n| quantity | mean abs error (normalised) |\n|---|---|")
    with torch.no_grad():
        for t in (1.0, 0.5, 0.05):
            x_t = t * noise + (1 - t) * target
            v = backbone.velocity(encoded, x_t, torch.full((n,), t))
            print(f"| one-step â0 at t = {t} | {err(x_t - t * v):.3f} |")
        for steps in (1, 2, 5, 10, 20):
            x = noise.clone()
            for i in range(steps):
                x = x - backbone.velocity(encoded, x, torch.full((n,), 1.0 - i / steps)) / steps
            print(f"| Euler sampling, {steps} steps | {err(x):.3f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True, type=existing_path)
    parser.add_argument("--dataset.root", dest="dataset_root", required=True, type=existing_path,
                        help="the demos the base trained on")
    args = parser.parse_args()
    register_plugin()
    sensitivity(args.policy_path)
    fit(args.policy_path, args.dataset_root)


if __name__ == "__main__":
    main()
