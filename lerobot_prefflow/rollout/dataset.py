"""Writing LeRobotDataset v3 datasets from the insertion env: the features, one frame, and the atomic writer.

Datasets are written into a temporary sibling folder (``.<name>.partial-<pid>``) and renamed onto the requested
root only after ``finalize()``, so an interrupted run never leaves a folder that looks like a valid dataset.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lerobot_prefflow.atomic import partial_sibling, remove_stale_partials, replace_folder
from lerobot_prefflow.data.stats import write_global_quantiles
from lerobot_prefflow.quiet import quiet_video_encoders
from lerobot_prefflow.sim.tasks import ACTION_NAMES, STATE_NAMES

CAMERAS = ("wrist", "front", "side")
INTERVENTION_KEY = "intervention"  # lerobot/rollout/context.py: DAgger datasets' per-frame flag


def dataset_features(image_size: int = 64, cameras=CAMERAS, intervention: bool = False) -> dict:
    """LeRobotDataset features: ``observation.images.<cam>`` (video), ``observation.state``, ``action``
    (+ ``intervention`` bool (1,), exactly as ``lerobot-rollout --strategy.type=dagger`` declares it)."""
    feats: dict = {}
    for cam in cameras:
        feats[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
    feats["observation.state"] = {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)}
    feats["action"] = {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)}
    if intervention:
        feats[INTERVENTION_KEY] = {"dtype": "bool", "shape": (1,), "names": None}
    return feats


def obs_to_frame(obs: dict, action: np.ndarray, task: str, intervention: bool | None = None) -> dict:
    """One ``add_frame`` dict from an env observation (taken *before* ``action``) and the executed action."""
    frame = {f"observation.images.{cam}": img for cam, img in obs["pixels"].items()}
    frame["observation.state"] = np.asarray(obs["agent_pos"], dtype=np.float32)
    frame["action"] = np.asarray(action, dtype=np.float32).reshape(len(ACTION_NAMES))
    frame["task"] = task
    if intervention is not None:
        frame[INTERVENTION_KEY] = np.array([bool(intervention)], dtype=bool)
    return frame


def default_repo_id(kind: str, task: str) -> str:
    return f"local/prefflow_{kind}_{task}"


@contextlib.contextmanager
def atomic_dataset(root: str | Path, repo_id: str, features: dict, fps: int = 30, overwrite: bool = False,
                   robot_type: str = "prefflow_insertion") -> Iterator:
    """Create a LeRobotDataset in a temp sibling of ``root``; on clean exit finalize it and move it to ``root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root).expanduser().resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists; pass --overwrite to replace it or choose another --output.root")
    root.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(root)  # left by a recording that was killed (a kill -9 runs no cleanup)
    tmp = partial_sibling(root)
    if tmp.exists():
        shutil.rmtree(tmp)
    quiet_video_encoders()
    ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=features, root=tmp, robot_type=robot_type,
                               use_videos=True)
    ok = False
    try:
        yield ds
        ok = True
    finally:
        try:
            ds.finalize()
            if ok:
                write_global_quantiles(tmp)  # LeRobot merges per-episode quantiles; see data/stats.py
        except Exception:  # noqa: BLE001 - finalize after a failure is best effort
            if ok:
                raise
        if ok:
            replace_folder(tmp, root)
        else:
            shutil.rmtree(tmp, ignore_errors=True)

