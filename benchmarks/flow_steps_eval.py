"""Frozen-base success at several flow-step counts on both splits (validation seeds only), with Wilson intervals.

    python benchmarks/flow_steps_eval.py --policy.path=<pretrained_model> --task usb --steps 1 10 \
        --splits demo deploy --episodes 30 [--batch-size 10] [--json out.json]

Each cell runs the same validation seeds (200 000+), `--batch-size` episodes stepped together with one batched
policy call per chunk (`sim.evaluation.evaluate_batched`, each episode's flow noise from its own seed), with the
checkpoint's `num_inference_steps` overridden.

`--pad-on-path` (a diagnostic, not pi05's sampler): pi05 pads the action to `max_action_dim` and LeRobot's loss ignores
the padded dims, so their velocity is never trained and, after the first Euler step, the padded dims of x_t leave
the path the network saw in training (x_pad = t·noise_pad). With this flag every velocity call sees x_pad put back on
that path; the real dims are integrated exactly as pi05 does.

`--dims-from-one-step 2` (a diagnostic, not pi05's sampler): every chunk is sampled at T steps and at one step from the
same noise, and the listed action dims (0 x, 1 y, 2 z, 3 yaw) are taken from the one-step chunk.
"""

from __future__ import annotations

import argparse
import json
import time

import common  # noqa: F401  (environment defaults, plugin registration)


def put_padding_on_path(policy) -> None:
    """Wrap `policy.model` so that every `denoise_step` sees x_t's padded dims at t·noise_pad (see the docstring)."""
    model, a = policy.model, policy.config.output_features["action"].shape[0]
    sample_actions, denoise_step = model.sample_actions, model.denoise_step
    noise_of_call = {}

    def sample_with_noise(*args, noise=None, **kwargs):
        noise_of_call["noise"] = noise
        return sample_actions(*args, noise=noise, **kwargs)

    def denoise_on_path(prefix_pad_masks, past_key_values, x_t, timestep):
        x_t = x_t.clone()
        x_t[..., a:] = timestep[:, None, None] * noise_of_call["noise"][..., a:]
        return denoise_step(prefix_pad_masks, past_key_values, x_t, timestep)

    model.sample_actions, model.denoise_step = sample_with_noise, denoise_on_path


def take_dims_from_one_step(policy, dims: list[int]) -> None:
    """Wrap `policy.model.sample_actions`: `dims` of the T-step chunk replaced by a one-step chunk's (same noise)."""
    model = policy.model
    sample_actions = model.sample_actions

    def mixed(*args, noise=None, **kwargs):
        chunk = sample_actions(*args, noise=noise, **kwargs)
        one = sample_actions(*args, noise=noise, num_steps=1)
        chunk[..., dims] = one[..., dims]
        return chunk

    model.sample_actions = mixed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True)
    parser.add_argument("--task", default="usb")
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--splits", nargs="+", default=["demo", "deploy"], choices=["demo", "deploy"])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed-offset", type=int, default=0, help="offset into the validation range")
    parser.add_argument("--batch-size", type=int, default=10)
    parser.add_argument("--pad-on-path", action="store_true", help="see the module docstring")
    parser.add_argument("--dims-from-one-step", type=int, nargs="+", default=None, help="see the module docstring")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import numpy as np

    from lerobot_prefflow.experiments.stats import wilson_interval
    from lerobot_prefflow.sim.evaluation import evaluate_batched
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.takeovers import LeRobotPolicyAdapter, env_config_for

    seeds = episode_seeds("validation", args.episodes, args.seed_offset)
    rows = []
    for split in args.splits:
        envs = [make_env(args.task, split, 64, None) for _ in range(min(args.batch_size, len(seeds)))]
        for steps in args.steps:
            adapter = LeRobotPolicyAdapter(args.policy_path, env_config_for(args.task, split, 64, None),
                                           overrides={"num_inference_steps": steps})
            if args.pad_on_path:
                put_padding_on_path(adapter.policy)
            if args.dims_from_one_step:
                take_dims_from_one_step(adapter.policy, args.dims_from_one_step)
            start = time.time()
            result = evaluate_batched(adapter, args.task, seeds, envs)
            k = int(sum(result["successes"]))
            lo, hi = wilson_interval(k, len(seeds))
            rows.append({"split": split, "flow_steps": steps, "successes": k, "episodes": len(seeds),
                         "wilson95": [lo, hi], "per_seed": [bool(s) for s in result["successes"]], "wall_s": round(time.time() - start, 1)})
            print(f"{split} T={steps}: {k}/{len(seeds)} [{100 * lo:.0f}, {100 * hi:.0f}] % "
                  f"({rows[-1]['wall_s']} s)", flush=True)
        for env in envs:
            env.close()
    print(f"\n| split | flow steps | success ({args.task}, validation) | 95 % Wilson |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['split']} | {r['flow_steps']} | {r['successes']}/{r['episodes']} | "
              f"[{100 * r['wilson95'][0]:.0f}, {100 * r['wilson95'][1]:.0f}] % |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "rows": rows, "seeds": [int(s) for s in np.asarray(seeds)]}, f, indent=2)


if __name__ == "__main__":
    main()
