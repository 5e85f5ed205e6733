"""The recorders: scripted-expert demonstrations, takeover episodes and expert videos, as LeRobotDataset v3 / mp4.

Takeover episodes follow ``lerobot-rollout --strategy.type=dagger --strategy.record_autonomous=true``
(lerobot/rollout/context.py and rollout/strategies/dagger.py, LeRobot 0.6): every control step is a frame with the
demo observation keys, ``action`` = the action executed on that step (the policy's while autonomous, the expert's
while correcting) and ``intervention`` = bool (1,), True on correction frames. The policy's proposal during a
correction is not recorded (DAgger does not record it either); regenerate robot chunks offline from the frames.
The gate and the correcting expert are :mod:`lerobot_prefflow.rollout.gate`'s; after a handback the policy is
``reset()`` (it replans from the new state).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lerobot_prefflow.rollout.dataset import CAMERAS, atomic_dataset, dataset_features, default_repo_id, obs_to_frame
from lerobot_prefflow.rollout.episodes import EpisodeStats, Policy, run_takeover_episode, summarize
from lerobot_prefflow.rollout.gate import GateConfig
from lerobot_prefflow.rollout.video import save_video, tile
from lerobot_prefflow.sim import make_env
from lerobot_prefflow.sim.expert import ScriptedExpert, expert_seed
from lerobot_prefflow.sim.seeds import episode_seeds
from lerobot_prefflow.sim.tasks import get_task


def record_demos(task: str, n_episodes: int, root: str | Path, repo_id: str | None = None, split: str = "demo",
                 seed_offset: int = 0, image_size: int = 64, episode_length: int | None = None,
                 overwrite: bool = False, progress: bool = True, max_attempts_factor: int = 3) -> dict:
    """Record ``n_episodes`` *successful* expert demonstrations as a LeRobotDataset v3 at ``root``.

    Seeds come from the ``demos`` range (``seeds.DEMO_SEED_BASE + seed_offset`` onwards); a seed whose expert
    rollout fails (rare) is skipped and reported. Returns a summary with the seeds used.
    """
    from tqdm import tqdm

    spec = get_task(task)
    env = make_env(task, split, image_size, episode_length)
    seeds = episode_seeds("demos", n_episodes * max_attempts_factor, seed_offset)
    used, failed, lengths = [], [], []
    try:
        with atomic_dataset(root, repo_id or default_repo_id("demos", task), dataset_features(image_size),
                            overwrite=overwrite) as ds:
            bar = tqdm(total=n_episodes, desc=f"demos {task}/{split}", disable=not progress, unit="ep")
            for seed in seeds:
                if len(used) >= n_episodes:
                    break
                base = env.unwrapped
                # Recorded action = the target the env actually applied (after its rate limit and workspace clip).
                frames: list = []
                applied: list[np.ndarray] = []
                result = _run_and_capture(env, seed, frames_out=frames, applied_out=applied)
                if not result["success"]:
                    failed.append(seed)
                    continue
                for (obs, _), act in zip(frames, applied, strict=True):
                    ds.add_frame(obs_to_frame(obs, act, base.task_description))
                ds.save_episode()
                used.append(seed)
                lengths.append(result["steps"])
                bar.update(1)
            bar.close()
            if len(used) < n_episodes:
                raise RuntimeError(
                    f"the expert succeeded on only {len(used)} of {len(seeds)} seeds; nothing was written"
                )
    finally:
        env.close()
    return {"task": task, "split": split, "root": str(Path(root).resolve()), "episodes": len(used),
            "seeds": used, "failed_seeds": failed, "mean_length": float(np.mean(lengths)) if lengths else 0.0}


def _run_and_capture(env, seed: int, frames_out: list, applied_out: list) -> dict:
    """Expert rollout that records (obs before action, action) and the applied target after each step."""
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    expert = ScriptedExpert(base.spec_task, fps=base.metadata["render_fps"])
    expert.reset(base.privileged_state(), seed=expert_seed(seed))
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        action = expert.act(base.privileged_state())
        frames_out.append((obs, action))
        obs, _, terminated, truncated, info = env.step(action)
        applied_out.append(base.target.astype(np.float32))
        steps += 1
    return {"seed": seed, "success": bool(info["is_success"]), "steps": steps, "recoveries": expert.recoveries}


def record_takeovers(policy: Policy, task: str, n_episodes: int, root: str | Path, repo_id: str | None = None,
                     split: str = "deploy", seed_offset: int = 0, image_size: int = 64,
                     episode_length: int | None = None, gate_cfg: GateConfig | None = None,
                     overwrite: bool = False, progress: bool = True, require_takeover: bool = False,
                     env=None, videos_dir: str | Path | None = None) -> dict:
    """Record ``n_episodes`` takeover episodes (DAgger schema, ``record_autonomous=True``) at ``root``.

    Seeds come from the ``takeovers`` range. With ``require_takeover`` only episodes with at least one takeover
    are kept (up to 3 x n_episodes seeds are tried). Per-episode statistics are also written to
    ``<root>/meta/prefflow_takeovers.json``. ``policy`` is a :class:`Policy` (e.g. :class:`LeRobotPolicyAdapter`);
    pass ``env`` to reuse an env the policy is bound to (:class:`BiasedScriptedPolicy`).
    """
    from tqdm import tqdm

    own_env = env is None
    env = env if env is not None else make_env(task, split, image_size, episode_length)
    seeds = episode_seeds("takeovers", n_episodes * (3 if require_takeover else 1), seed_offset)
    kept: list[EpisodeStats] = []
    skipped: list[int] = []
    try:
        with atomic_dataset(root, repo_id or default_repo_id("takeovers", task),
                            dataset_features(image_size, intervention=True), overwrite=overwrite) as ds:
            bar = tqdm(total=n_episodes, desc=f"takeovers {task}/{split}", disable=not progress, unit="ep")
            for seed in seeds:
                if len(kept) >= n_episodes:
                    break
                frames: list = []
                st = run_takeover_episode(env, policy, seed, gate_cfg,
                                          on_frame=lambda o, a, h, frames=frames: frames.append((o, a, h)))
                if require_takeover and st.takeovers == 0:
                    skipped.append(seed)
                    continue
                desc = env.unwrapped.task_description
                for o, a, h in frames:
                    ds.add_frame(obs_to_frame(o, a, desc, intervention=h))
                ds.save_episode()
                if videos_dir is not None:
                    save_video([tile(o["pixels"]) for o, _, _ in frames],
                               Path(videos_dir) / f"episode_{len(kept):03d}_seed{seed}.mp4")
                kept.append(st)
                bar.update(1)
                bar.set_postfix(takeovers=st.takeovers, to_s=f"{st.takeover_seconds:.1f}", ok=st.success)
            bar.close()
            if len(kept) < n_episodes:
                raise RuntimeError(
                    f"only {len(kept)} of {len(seeds)} episodes had a takeover; nothing was written. "
                    "Drop --require-takeover or record more episodes."
                )
            summary = {**summarize(kept), "task": task, "split": split, "gate": asdict(gate_cfg or GateConfig()),
                       "skipped_seeds_without_takeover": skipped, "per_episode": [asdict(s) for s in kept]}
            (Path(ds.root) / "meta" / "prefflow_takeovers.json").write_text(json.dumps(summary, indent=2))
    finally:
        if own_env:
            env.close()
    summary["root"] = str(Path(root).resolve())
    return summary


def expert_video(task: str, seed: int, out: str | Path, split: str = "demo", image_size: int = 128,
                 episode_length: int | None = None, hold_frames: int = 15) -> dict:
    """Roll the expert out and save the tiled three-camera video; returns the rollout summary."""
    env = make_env(task, split, image_size, episode_length)
    frames: list = []
    applied: list = []
    try:
        result = _run_and_capture(env, seed, frames_out=frames, applied_out=applied)
        base = env.unwrapped
        last = {c: base.render_camera(c) for c in CAMERAS}
    finally:
        env.close()
    images = [tile(obs["pixels"]) for obs, _ in frames] + [tile(last)] * hold_frames
    save_video(images, out)
    return {**result, "out": str(out), "frames": len(images)}
