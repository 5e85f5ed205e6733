"""Frozen-base closed-loop success with diagnostic samplers, not pi05's own (issue 19; docs/flow_steps_base.md).

    python benchmarks/flow_steps_samplers.py --policy.path=<pretrained_model> --task usb --steps 10 \
        --splits demo deploy --episodes 30 --variants pad_on_path
    python benchmarks/flow_steps_samplers.py --policy.path=<pretrained_model> --task sata --splits deploy \
        --steps 10 --episodes 50 --variants dims_from_one_step --dims 0 1

pi05's own sampler at several step counts is the sweep: `python -m benchmarks.sweep --grid
configs/sweeps/flow_steps_base.json --policy.path=<pretrained_model>`. The variants here:

- `pad_on_path`: pi05 pads the action to `max_action_dim` and LeRobot's loss ignores the padded dims, so their
  velocity is never trained and, after the first Euler step, the padded dims of x_t leave the path the network saw
  in training (x_pad = t·noise_pad). Here every velocity call sees x_pad put back on that path; the real dims are
  integrated exactly as pi05 does.
- `dims_from_one_step`: every chunk is sampled at T steps and at one step from the same noise, and `--dims`
  (0 x, 1 y, 2 z, 3 yaw) are taken from the one-step chunk.
- `pi05`: pi05's sampler through the same code, a check against the sweep's row.

Each variant samples with the base's own calls through public APIs: `PI05Backbone.encode` (pi05's prefix pass),
`PI05Backbone.velocity` (its `denoise_step`) and LeRobot's `euler_integrate`, as `PI05Pytorch.sample_actions`
calls them (RTC off), then the adapter's processors. Episodes run in `evaluate_batched`'s waves on validation
seeds, each episode's flow noise from its own seed (drawn as `LeRobotPolicyAdapter.act_chunks` draws it), so the
rows are paired with each other and with the sweep's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import env_actions, existing_path, policy_observation, success_cell, success_row  # noqa: E402

VARIANTS = ("pi05", "pad_on_path", "dims_from_one_step")


class VariantSampler:
    """What `evaluate_batched` calls (`act_chunks`), sampling the adapter's pi05 base with a diagnostic sampler."""

    def __init__(self, adapter, variant: str, steps: int, dims: list[int] | None):
        from lerobot_prefflow.backbones.pi05 import PI05Backbone

        self.adapter, self.variant, self.steps, self.dims = adapter, variant, steps, dims
        self.backbone = PI05Backbone(adapter.policy)

    def integrate(self, encoded, noise, steps: int):
        from lerobot.policies.common.flow_matching import euler_integrate

        a = self.backbone.action_dim

        def velocity(x_t, t):
            if self.variant == "pad_on_path":
                x_t = x_t.clone()
                x_t[..., a:] = t[:, None, None] * noise[..., a:]
            return self.backbone.velocity(encoded, x_t, t)

        return euler_integrate(velocity, noise.clone(), steps)

    def act_chunks(self, observations, task: str, generators):
        import numpy as np
        import torch

        observation = policy_observation(self.adapter, observations, task)
        noise = torch.cat([torch.normal(0.0, 1.0, size=self.adapter.noise_shape(), generator=g, dtype=torch.float32)
                           for g in generators])
        with torch.inference_mode():
            encoded = self.backbone.encode(observation)
            chunk = self.integrate(encoded, noise, self.steps)
            if self.variant == "dims_from_one_step":
                chunk[..., self.dims] = self.integrate(encoded, noise, 1)[..., self.dims]
        cfg = self.adapter.policy.config
        chunk = chunk[:, : cfg.n_action_steps, : self.backbone.action_dim]  # pi05 unpads to the real action dims
        return np.stack([env_actions(self.adapter, chunk[:, k]) for k in range(chunk.shape[1])], axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True, type=existing_path,
                        help="a pi05 / pi05_small checkpoint")
    parser.add_argument("--task", default="usb")
    parser.add_argument("--splits", nargs="+", default=["demo", "deploy"])
    parser.add_argument("--steps", type=int, nargs="+", default=[10], help="flow steps T")
    parser.add_argument("--variants", nargs="+", default=["pad_on_path"], choices=VARIANTS)
    parser.add_argument("--dims", type=int, nargs="+", default=None,
                        help="dims_from_one_step: the action dims taken from the one-step chunk")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed-offset", type=int, default=0, help="offset into the validation range")
    parser.add_argument("--batch-size", type=int, default=10)
    parser.add_argument("--episode-length", type=int, default=None, help="default: the env's (300)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if "dims_from_one_step" in args.variants and not args.dims:
        parser.error("--variants dims_from_one_step needs --dims (0 x, 1 y, 2 z, 3 yaw)")

    from lerobot_prefflow.rollout.evaluation import evaluate_batched
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    seeds = episode_seeds("validation", args.episodes, args.seed_offset)
    rows = []
    for split in args.splits:
        envs = [make_env(args.task, split, 64, args.episode_length) for _ in range(min(args.batch_size, len(seeds)))]
        try:
            for steps in args.steps:
                adapter = LeRobotPolicyAdapter(args.policy_path, env_config_for(args.task, split, 64,
                                                                                args.episode_length))
                if adapter.policy.config.type not in ("pi05", "pi05_small"):
                    parser.error(f"--policy.path must be a pi05-family base (got type {adapter.policy.config.type})")
                for variant in args.variants:
                    start = time.time()
                    result = evaluate_batched(VariantSampler(adapter, variant, steps, args.dims), args.task, seeds,
                                              envs)
                    rows.append(success_row(result["successes"], split=split, flow_steps=steps, variant=variant,
                                            dims=args.dims if variant == "dims_from_one_step" else None,
                                            wall_s=round(time.time() - start, 1)))
                    print(f"{split} T={steps} {variant}: {success_cell(rows[-1])} ({rows[-1]['wall_s']} s)",
                          flush=True)
        finally:
            for env in envs:
                env.close()
    print(f"\n| split | flow steps | sampler | success ({args.task}, validation) | 95 % Wilson |\n"
          "|---|---|---|---|---|")
    for r in rows:
        dims = f" (dims {' '.join(map(str, r['dims']))})" if r["dims"] else ""
        print(f"| {r['split']} | {r['flow_steps']} | {r['variant']}{dims} | {success_cell(r)} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "seeds": seeds, "rows": rows}, f, indent=2, default=str)


if __name__ == "__main__":
    main()
