"""Takeover and demo datasets in the exact layouts LeRobot's recorders write, for tests and smoke runs.

* DAgger (`lerobot-rollout --strategy.type=dagger`, `lerobot/rollout/context.py`): the robot's observation
  features (`observation.images.<cam>` video, `observation.state` with joint names), `action` with names, and
  `intervention` = bool (1,) with `names: None`.
* HIL-SERL (`ReplayBuffer.to_lerobot_dataset`, `lerobot/rl/buffer.py`): `observation.*`, `action`,
  `next.reward` float32 (1,), `next.done` bool (1,), `complementary_info.discrete_penalty` and
  `complementary_info.is_intervention`, both float32 (1,) as `guess_feature_info` types them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

TASK = "insert the usb connector into the port"


def robot_features(cameras: Sequence[str], image_size: int, state_dim: int, action_dim: int,
                   use_videos: bool = True) -> dict:
    feats = {
        cam: {"dtype": "video" if use_videos else "image", "shape": (image_size, image_size, 3),
              "names": ["height", "width", "channels"]}
        for cam in cameras
    }
    feats["observation.state"] = {"dtype": "float32", "shape": (state_dim,),
                                  "names": [f"joint_{i}.pos" for i in range(state_dim)]}
    feats["action"] = {"dtype": "float32", "shape": (action_dim,),
                       "names": [f"joint_{i}.pos" for i in range(action_dim)]}
    return feats


def write_takeover_dataset(root: str | Path, flags_per_episode: Sequence[Sequence[bool]], *,
                           layout: str = "dagger", repo_id: str = "local/rollout_test",
                           cameras: Sequence[str] = ("observation.images.wrist", "observation.images.front"),
                           image_size: int = 32, state_dim: int = 10, action_dim: int = 4, fps: int = 30,
                           seed: int = 0, use_videos: bool = True,
                           states_per_episode: Sequence[np.ndarray] | None = None):
    """One episode per entry of `flags_per_episode` (its per-frame takeover flags). Actions encode
    (episode, frame) so tests can check chunks: action[j] = episode + frame / 1000 + j / 10. States are random
    unless `states_per_episode` gives them ((T, state_dim) per episode, e.g. a smooth path with known jumps)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    feats = robot_features(cameras, image_size, state_dim, action_dim, use_videos)
    if layout == "dagger":
        feats["intervention"] = {"dtype": "bool", "shape": (1,), "names": None}
    elif layout == "hil_serl":
        feats["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
        feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
        feats["complementary_info.discrete_penalty"] = {"dtype": "float32", "shape": (1,), "names": None}
        feats["complementary_info.is_intervention"] = {"dtype": "float32", "shape": (1,), "names": None}
    elif layout != "none":
        raise ValueError(layout)
    ds = LeRobotDataset.create(repo_id, fps, feats, root=root, robot_type="so101_follower", use_videos=use_videos)
    for e, flags in enumerate(flags_per_episode):
        for f, flag in enumerate(flags):
            frame = {cam: rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8) for cam in cameras}
            frame["observation.state"] = (rng.uniform(-1, 1, state_dim) if states_per_episode is None
                                          else np.asarray(states_per_episode[e][f])).astype(np.float32)
            frame["action"] = (e + f / 1000 + np.arange(action_dim) / 10).astype(np.float32)
            frame["task"] = TASK
            if layout == "dagger":
                frame["intervention"] = np.array([bool(flag)], dtype=bool)
            elif layout == "hil_serl":
                frame["next.reward"] = np.array([0.0], dtype=np.float32)
                frame["next.done"] = np.array([f == len(flags) - 1], dtype=bool)
                frame["complementary_info.discrete_penalty"] = np.array([0.0], dtype=np.float32)
                frame["complementary_info.is_intervention"] = np.array([1.0 if flag else 0.0], dtype=np.float32)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds


def write_demo_dataset(root: str | Path, lengths: Sequence[int], **kwargs):
    """Expert demos (the sim's demo recorder layout: cameras, state, action; no flag)."""
    return write_takeover_dataset(root, [[False] * n for n in lengths], layout="none",
                                  repo_id=kwargs.pop("repo_id", "local/demos_test"), **kwargs)
