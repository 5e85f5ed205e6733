"""Meta-World episodes written as LeRobotDataset v3: scripted-expert demos and takeovers of a frozen base.

The datasets have the features ``--env.type=prefflow_metaworld`` gives a policy (``observation.image`` video,
``observation.state`` = ``agent_pos``, ``action``, with LeRobot's Meta-World names), so a base trained on the demos
runs under ``lerobot-eval`` as it was trained. Takeover datasets add ``intervention`` = bool (1,), as
``lerobot-rollout --strategy.type=dagger`` records it and ``prefflow-pairs`` reads it. Both are written with the
insertion sim's recorder (:func:`lerobot_prefflow.rollout.dataset.atomic_dataset`: LeRobot's own writer, in a
temporary folder moved into place once finished).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lerobot_prefflow.metaworld import canonical_task, task_description
from lerobot_prefflow.rollout.dataset import INTERVENTION_KEY, atomic_dataset

FPS = 80  # LeRobot's Meta-World rate (lerobot.sim.integrations.metaworld.sim_settings)
ROBOT_TYPE = "sawyer"
# LeRobot's names for Meta-World's state and action (sim_settings), kept here so that building the features needs
# no Meta-World import.
STATE_NAMES = ("eef.x", "eef.y", "eef.z", "gripper.opening")
ACTION_NAMES = ("eef.delta.x", "eef.delta.y", "eef.delta.z", "gripper.command")
IMAGE_KEY = "observation.image"  # LeRobot's key for an env's single `pixels` image (preprocess_observation)


def dataset_features(image_size: int, intervention: bool = False) -> dict:
    feats = {
        IMAGE_KEY: {"dtype": "video", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
    }
    if intervention:
        feats[INTERVENTION_KEY] = {"dtype": "bool", "shape": (1,), "names": None}
    return feats


def obs_to_frame(obs: dict, action: np.ndarray, task: str, intervention: bool | None = None) -> dict:
    """One ``add_frame`` dict from the observation *before* ``action`` and the action applied on it."""
    frame = {IMAGE_KEY: np.asarray(obs["pixels"], dtype=np.uint8),
             "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
             "action": np.asarray(action, dtype=np.float32).reshape(len(ACTION_NAMES)), "task": task}
    if intervention is not None:
        frame[INTERVENTION_KEY] = np.array([bool(intervention)], dtype=bool)
    return frame


def _write_episode(ds, frames: list, task: str, intervention: bool) -> None:
    for obs, action, human in frames:
        ds.add_frame(obs_to_frame(obs, action, task, human if intervention else None))
    ds.save_episode()


def record_demos(task: str, seeds: list[int], n_episodes: int, root: str | Path, image_size: int = 64,
                 episode_length: int | None = None, repo_id: str | None = None) -> dict:
    """``n_episodes`` successful scripted-expert episodes, from the first of ``seeds`` on (a failed one is skipped
    and reported); raises, writing nothing, when ``seeds`` run out first."""
    from lerobot_prefflow.metaworld.env import make_env
    from lerobot_prefflow.metaworld.expert import run_episode

    task = canonical_task(task)
    kwargs = {} if episode_length is None else {"episode_length": episode_length}
    env = make_env(task, image_size=image_size, **kwargs)
    used, failed, lengths = [], [], []
    try:
        with atomic_dataset(root, repo_id or f"local/demos_{task}", dataset_features(image_size), fps=FPS,
                            robot_type=ROBOT_TYPE) as ds:
            for seed in seeds:
                if len(used) == n_episodes:
                    break
                frames: list = []
                result = run_episode(env, seed, on_frame=lambda o, a, h: frames.append((o, a, h)))
                if not result.success:
                    failed.append(seed)
                    continue
                _write_episode(ds, frames, task_description(task), intervention=False)
                used.append(seed)
                lengths.append(result.steps)
            if len(used) < n_episodes:
                raise RuntimeError(f"the scripted expert solved {task} on only {len(used)} of {len(seeds)} seeds "
                                   f"({n_episodes} demos wanted); nothing was written")
    finally:
        env.close()
    return {"task": task, "episodes": len(used), "seeds": used, "failed_seeds": failed,
            "mean_length": float(np.mean(lengths))}


def record_takeovers(policy, task: str, seeds: list[int], n_episodes: int, root: str | Path, takeover_cfg: dict,
                     image_size: int = 64, episode_length: int | None = None, require_takeover: bool = True,
                     repo_id: str | None = None) -> dict:
    """``n_episodes`` episodes of the frozen ``policy`` (``reset()``, ``act(obs, task)``; e.g. the insertion sim's
    ``LeRobotPolicyAdapter``) with the scripted expert taking over (:class:`~.expert.DisagreementTakeover`,
    ``takeover_cfg`` its fields), recorded in DAgger's schema: ``action`` is what ran, ``intervention`` True on the
    expert's frames. With ``require_takeover``, episodes without a takeover are skipped (they give no pair).

    Per-episode statistics go to ``<root>/meta/prefflow_takeovers.json``, as the insertion sim's recorder writes.
    """
    from lerobot_prefflow.metaworld.env import make_env
    from lerobot_prefflow.metaworld.expert import run_episode
    from lerobot_prefflow.metaworld.takeover import DisagreementTakeover

    task = canonical_task(task)
    kwargs = {} if episode_length is None else {"episode_length": episode_length}
    env = make_env(task, image_size=image_size, **kwargs)
    takeover = DisagreementTakeover(**takeover_cfg)
    kept, skipped = [], []
    try:
        with atomic_dataset(root, repo_id or f"local/takeovers_{task}", dataset_features(image_size, True),
                            fps=FPS, robot_type=ROBOT_TYPE) as ds:
            for seed in seeds:
                if len(kept) == n_episodes:
                    break
                if hasattr(policy, "seed"):  # the flow noise from the episode's seed: a rerun is identical
                    policy.seed(seed)
                frames: list = []
                result = run_episode(env, seed, policy=policy, takeover=takeover,
                                     on_frame=lambda o, a, h: frames.append((o, a, h)))
                if require_takeover and not result.segments:
                    skipped.append(seed)
                    continue
                _write_episode(ds, frames, task_description(task), intervention=True)
                kept.append(result)
            if len(kept) < n_episodes:
                raise RuntimeError(f"only {len(kept)} of {len(seeds)} episodes had a takeover ({n_episodes} wanted); "
                                   "nothing was written. Lower the takeover threshold or give more seeds")
            summary = summarize(kept)
            summary.update(task=task, takeover={"threshold": takeover.threshold, "hold_steps": takeover.hold_steps},
                           skipped_seeds_without_takeover=skipped, per_episode=[asdict(r) for r in kept])
            (Path(ds.root) / "meta" / "prefflow_takeovers.json").write_text(json.dumps(summary, indent=2))
    finally:
        env.close()
    return summary


def summarize(results: list) -> dict:
    """The takeover statistics the benchmark reports (the insertion recorder's keys where they mean the same)."""
    n = len(results)
    with_takeover = [r for r in results if r.segments]
    return {
        "episodes": n,
        "success_rate": float(np.mean([r.success for r in results])) if n else 0.0,
        "episodes_with_takeover": len(with_takeover),
        "takeovers_per_episode": float(np.mean([len(r.segments) for r in results])) if n else 0.0,
        "takeover_seconds_per_episode": float(np.mean([r.expert_steps / FPS for r in results])) if n else 0.0,
        "expert_step_fraction": float(sum(r.expert_steps for r in results) / max(1, sum(r.steps for r in results))),
    }
