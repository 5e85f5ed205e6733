"""Writing LeRobotDataset v3 datasets and mp4 videos from the insertion env.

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
from lerobot_prefflow.sim.tasks import ACTION_NAMES, STATE_NAMES, get_task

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


def make_env(task: str, split: str = "demo", image_size: int = 64, episode_length: int | None = None,
             observation_type: str = "pixels_agent_pos"):
    """``gym.make`` of the registered env (TimeLimit included)."""
    import gymnasium as gym

    import lerobot_prefflow.sim as sim

    kwargs = {"split": split, "image_size": image_size, "observation_type": observation_type}
    if episode_length is not None:
        kwargs["max_episode_steps"] = episode_length
    return gym.make(sim.gym_id(task), **kwargs)


def record_demos(task: str, n_episodes: int, root: str | Path, repo_id: str | None = None, split: str = "demo",
                 seed_offset: int = 0, image_size: int = 64, episode_length: int | None = None,
                 overwrite: bool = False, progress: bool = True, max_attempts_factor: int = 3) -> dict:
    """Record ``n_episodes`` *successful* expert demonstrations as a LeRobotDataset v3 at ``root``.

    Seeds come from the ``demos`` range (``seeds.DEMO_SEED_BASE + seed_offset`` onwards); a seed whose expert
    rollout fails (rare) is skipped and reported. Returns a summary with the seeds used.
    """
    from tqdm import tqdm

    from lerobot_prefflow.sim.seeds import episode_seeds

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
    from lerobot_prefflow.sim.expert import ScriptedExpert, expert_seed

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


# --------------------------------------------------------------------- video
def tile(pixels: dict, cameras=CAMERAS) -> np.ndarray:
    """The cameras side by side, one HWC uint8 image."""
    return np.concatenate([pixels[c] for c in cameras if c in pixels], axis=1)


def save_video(frames: list[np.ndarray] | np.ndarray, path: str | Path, fps: int = 30) -> Path:
    """Write HWC uint8 frames to an H.264 mp4 (PyAV; sizes are padded to even numbers)."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        stream.options = {"crf": "18"}
        for f in frames:
            if (ph, pw) != (h, w):
                f = np.pad(f, ((0, ph - h), (0, pw - w), (0, 0)))
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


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
