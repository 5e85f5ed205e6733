"""Small pairs datasets written with LeRobot's own API, for tests, benchmarks and smoke runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, ROLE_ANCHOR, ROLE_PAIR, SEED, SOURCE_EPISODE, SOURCE_FRAME, pair_features


def write_synthetic_pairs_dataset(
    root: str | Path,
    repo_id: str = "local/prefflow_pairs_synthetic",
    camera_keys: tuple[str, ...] = ("observation.images.wrist", "observation.images.front"),
    image_size: int = 64,
    state_dim: int = 10,
    action_dim: int = 4,
    scored_steps: int = 10,
    episodes: int = 4,
    frames_per_episode: int = 8,
    fps: int = 30,
    seed: int = 0,
    use_videos: bool = False,
):
    """A pairs dataset in the `lerobot_prefflow.data.schema` layout with random content.

    Even episodes hold pairs in which the human chunk is the robot chunk shifted by +0.5 (so a scorer can learn
    the preference); odd episodes hold anchors.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    features = {
        key: {"dtype": "video" if use_videos else "image", "shape": (image_size, image_size, 3),
              "names": ["height", "width", "channels"]}
        for key in camera_keys
    }
    features["observation.state"] = {"dtype": "float32", "shape": (state_dim,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    features.update(pair_features(scored_steps, action_dim))
    dataset = LeRobotDataset.create(repo_id, fps, features, root=root, use_videos=use_videos)
    for episode in range(episodes):
        is_pair = episode % 2 == 0
        for frame in range(frames_per_episode):
            robot = rng.uniform(-0.5, 0.5, (scored_steps, action_dim)).astype(np.float32)
            human = (robot + 0.5).astype(np.float32) if is_pair else rng.uniform(-1, 1, robot.shape).astype(np.float32)
            row = {key: rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8) for key in camera_keys}
            row.update({
                "observation.state": rng.uniform(-1, 1, state_dim).astype(np.float32),
                "action": human[0],
                HUMAN_CHUNK: human,
                ROBOT_CHUNK: robot if is_pair else np.zeros_like(robot),
                ROLE: np.array([ROLE_PAIR if is_pair else ROLE_ANCHOR], dtype=np.float32),
                SEED: np.array([episode * 1000 + frame], dtype=np.int64),
                SOURCE_EPISODE: np.array([episode], dtype=np.int64),
                SOURCE_FRAME: np.array([frame], dtype=np.int64),
                "task": "insert the usb connector into the port",
            })
            dataset.add_frame(row)
        dataset.save_episode()
    dataset.finalize()
    return dataset
