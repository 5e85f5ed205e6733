"""Where the frozen sim base's flow steps lose precision (issue 19, item 1).

    python benchmarks/flow_steps_diagnostics.py --policy.path=<pretrained_model> --dataset.root=<demos root> \
        [--frames 64] [--seeds 8] [--json out.json]

On `--frames` training frames spread over the demos, everything in millimetres (x, y, z) and degrees (yaw) via the
dataset's action quantiles (pi05 normalises actions to [-1, 1] between q01 and q99), over the executed first
`n_action_steps` of each chunk:
1. Units: one normalised unit and the task's clearance in normalised units.
2. Straight-path clean estimate â0 = x_t − t·v(x_t, t) with x_t = t·noise + (1 − t)·a, per flow time t (what the loss
   trains, weighted by pi05's Beta(1.5, 1) time density, which is ∝ t^0.5 and vanishes at the clean end t = 0).
3. Euler sampling with T steps from `--seeds` noise draws per frame: mean |error| against the recorded chunk, the
   spread across noise draws at a fixed frame (std), and the per-frame bias of the mean sample. Variants:
   `pad_on_path`: pi05 pads the 4-D action to `max_action_dim` and LeRobot's loss ignores the padded dims, so their
   velocity is never trained; here they are put back on the training path (x_pad = t·noise_pad) after every step.
4. Along the T=10 trajectory: the clean estimate at every step (its error and its spread over noise draws), and the
   RMS of the padded dims of x_t against the t·RMS(noise) the network saw in training.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path, register_plugin  # noqa: E402

DIMS = ("x mm", "y mm", "z mm", "yaw °")
CLEARANCE = {"usb": 0.0004, "ethernet": 0.0005, "sata": 0.0003, "charger": 0.0005}


def _row(values: np.ndarray) -> str:
    return " | ".join(f"{v:.3f}" for v in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True, type=existing_path)
    parser.add_argument("--dataset.root", dest="dataset_root", required=True, type=existing_path)
    parser.add_argument("--task", default="usb")
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 2, 3, 5, 10])
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import torch

    register_plugin()
    torch.set_num_threads(1)

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_prefflow.backbones.pi05 import PI05Backbone

    cfg = PreTrainedConfig.from_pretrained(args.policy_path)
    policy = get_policy_class(cfg.type).from_pretrained(args.policy_path).eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=args.policy_path)
    ds = LeRobotDataset("local/diagnostics", root=args.dataset_root,
                        delta_timestamps={"action": [i / 30 for i in range(cfg.chunk_size)]})
    stats = ds.meta.stats["action"]
    unit = (np.asarray(stats["q99"]) - np.asarray(stats["q01"])) / 2  # m or rad per normalised unit
    unit = unit * np.array([1e3, 1e3, 1e3, 180 / np.pi])  # mm and degrees
    out: dict = {"args": vars(args), "unit_mm_deg": unit.tolist()}
    clearance_mm = 1e3 * CLEARANCE[args.task]
    print(f"one normalised unit = {_row(unit)} ({', '.join(DIMS)}); clearance {clearance_mm:.2f} mm = "
          f"{clearance_mm / unit[0]:.3f} (x) / {clearance_mm / unit[1]:.3f} (y) normalised units; "
          f"noise std 1 = {unit[0]:.2f} mm in x")

    indices = np.linspace(0, len(ds) - 1, args.frames).astype(int).tolist()
    items = [ds[i] for i in indices]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
    batch["task"] = [it["task"] for it in items]
    batch = pre(batch)
    backbone = PI05Backbone(policy)
    n, a, h = args.frames, batch["action"].shape[-1], cfg.n_action_steps
    pad = cfg.max_action_dim
    k = args.seeds
    with torch.no_grad():
        encoded = backbone.repeat(backbone.encode(batch), k)  # row i*k + j: frame i, noise draw j
    target = torch.zeros(n * k, cfg.chunk_size, pad)
    target[:, :, :a] = batch["action"].repeat_interleave(k, 0)
    noise = torch.randn(target.shape, generator=torch.Generator().manual_seed(0))
    out["noise_padded_dims"] = pad - a

    def per_dim(x: torch.Tensor) -> np.ndarray:
        """mean |x − target| over frames, draws and the executed steps, per real dim, in mm / degrees."""
        return (x[:, :h, :a] - target[:, :h, :a]).abs().mean(dim=(0, 1)).numpy() * unit

    def spread(x: torch.Tensor) -> np.ndarray:
        """std over the noise draws at a fixed frame, averaged over frames and steps, mm / degrees."""
        xs = x[:, :h, :a].reshape(n, k, h, a)
        return xs.std(dim=1).mean(dim=(0, 1)).numpy() * unit

    def bias(x: torch.Tensor) -> np.ndarray:
        """|mean over draws − target|, averaged over frames and steps, mm / degrees."""
        xs = x[:, :h, :a].reshape(n, k, h, a).mean(dim=1)
        return (xs - target[::k, :h, :a]).abs().mean(dim=(0, 1)).numpy() * unit

    def vel(x: torch.Tensor, t: float) -> torch.Tensor:
        return backbone.velocity(encoded, x, torch.full((n * k,), t))

    print("\n| straight path, t | â0 mean abs error " + " | ".join(DIMS) + " | velocity MSE (real dims) | "
          "Beta(1.5,1) mass of t ± 0.05 |\n|---|---|---|---|---|---|---|")
    out["straight"] = []
    beta_cdf = lambda u: float(np.clip(u, 0, 1) ** 1.5)  # noqa: E731
    with torch.no_grad():
        for t in (1.0, 0.9, 0.7, 0.5, 0.3, 0.2, 0.1, 0.05, 0.02):
            x_t = t * noise + (1 - t) * target
            v = vel(x_t, t)
            err = per_dim(x_t - t * v)
            mse = float(((v - (noise - target))[..., :a] ** 2).mean())
            mass = beta_cdf(t + 0.05) - beta_cdf(t - 0.05)
            out["straight"].append({"t": t, "err": err.tolist(), "vel_mse": mse, "beta_mass": mass})
            print(f"| {t} | {_row(err)} | {mse:.4f} | {mass:.3f} |")

        print("\n| Euler steps | variant | mean abs error " + " | ".join(DIMS) + " | spread over noise draws "
              + " | ".join(DIMS) + " | bias of the mean sample x, y mm |\n|---|---|" + "---|" * 10)
        out["euler"] = []
        for steps in args.steps:
            for variant in ("pi05", "pad_on_path"):
                if variant == "pad_on_path" and (steps == 1 or pad == a):
                    continue
                x = noise.clone()
                for i in range(steps):
                    t = 1.0 - i / steps
                    x = x - vel(x, t) / steps
                    if variant == "pad_on_path":
                        x[..., a:] = (t - 1 / steps) * noise[..., a:]
                e, s, b = per_dim(x), spread(x), bias(x)
                out["euler"].append({"steps": steps, "variant": variant, "err": e.tolist(), "spread": s.tolist(),
                                     "bias": b.tolist()})
                print(f"| {steps} | {variant} | {_row(e)} | {_row(s)} | {b[0]:.3f}, {b[1]:.3f} |")

        print("\n| T=10 step | t | clean estimate error " + " | ".join(DIMS) + " | its spread x, y, z mm | "
              "RMS of padded x_t / t·RMS(noise) |\n|---|---|" + "---|" * 7)
        out["trajectory"] = []
        x = noise.clone()
        for i in range(10):
            t = 1.0 - i / 10
            v = vel(x, t)
            est = x - t * v
            e, s = per_dim(est), spread(est)
            ratio = float(x[..., a:].pow(2).mean().sqrt() / (t * noise[..., a:].pow(2).mean().sqrt())) \
                if pad > a else float("nan")
            out["trajectory"].append({"step": i, "t": t, "err": e.tolist(), "spread": s.tolist(), "pad_ratio": ratio})
            print(f"| {i} | {t:.1f} | {_row(e)} | {s[0]:.3f}, {s[1]:.3f}, {s[2]:.3f} | {ratio:.2f} |")
            x = x - v / 10
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2, default=str)


if __name__ == "__main__":
    main()
