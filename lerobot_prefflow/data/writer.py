"""Writing the pairs dataset: one LeRobotDataset v3 episode per takeover episode with pairs, one per demo episode
with anchors, built inside the work folder from the finished units (see `work.py`)."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..quiet import quiet_video_encoders
from .pairs_config import PairsConfig, PairsError
from .plan import Plan
from .schema import (
    HUMAN_CHUNK,
    ROBOT_CHUNK,
    ROLE,
    ROLE_ANCHOR,
    ROLE_PAIR,
    SEED,
    SOURCE_EPISODE,
    SOURCE_FRAME,
    pair_features,
)
from .sources import Source
from .windows import chunk_at
from .work import load_unit


def use_videos_for(cfg: PairsConfig, takeovers: Source, cameras: Sequence[str]) -> bool:
    """`--output.use_videos`, or by default as the takeover dataset stores its cameras."""
    if cfg.output.use_videos is not None:
        return cfg.output.use_videos
    return any(takeovers.features[c]["dtype"] == "video" for c in cameras)


def output_features(takeovers: Source, cameras: Sequence[str], scored_steps: int, action_dim: int,
                    use_videos: bool) -> dict:
    feats = {}
    for cam in cameras:
        src = takeovers.features[cam]
        feats[cam] = {"dtype": "video" if use_videos else "image", "shape": tuple(src["shape"]),
                      "names": src.get("names")}
    for key in ("observation.state", "action"):
        if key in takeovers.features:
            src = takeovers.features[key]
            feats[key] = {"dtype": src["dtype"], "shape": tuple(src["shape"]), "names": src.get("names")}
    feats.update(pair_features(scored_steps, action_dim))
    return feats


def _to_hwc_uint8(value) -> np.ndarray:
    import torch

    t = value if isinstance(value, torch.Tensor) else torch.as_tensor(np.asarray(value))
    if t.dtype != torch.uint8:
        t = (t.float().clamp(0, 1) * 255.0).round().to(torch.uint8)
    if t.ndim == 3 and t.shape[0] in (1, 3) and t.shape[-1] not in (1, 3):
        t = t.permute(1, 2, 0)
    return t.contiguous().numpy()


def _frame(item: dict, cameras, features: dict, human: np.ndarray, robot: np.ndarray, role: float, seed: int,
           episode: int, frame: int) -> dict:
    row = {cam: _to_hwc_uint8(item[cam]) for cam in cameras}
    for key in ("observation.state", "action"):
        if key in features:
            row[key] = np.asarray(item[key], dtype=np.float32).reshape(features[key]["shape"])
    row.update({
        HUMAN_CHUNK: human.astype(np.float32), ROBOT_CHUNK: robot.astype(np.float32),
        ROLE: np.array([role], dtype=np.float32), SEED: np.array([seed], dtype=np.int64),
        SOURCE_EPISODE: np.array([episode], dtype=np.int64), SOURCE_FRAME: np.array([frame], dtype=np.int64),
        "task": str(item.get("task", "")),
    })
    return row


@contextlib.contextmanager
def single_frame_stats_fix():
    """LeRobot's `get_feature_stats` (0.6.1 and still 0.7.1) reduces an (N, K, A) feature to (A,) stats when N ≥ 2
    but keeps (K, A) when N = 1 (its fewer-than-2-rows path reduces axis 0 only), so a 1-frame episode (a takeover
    segment of exactly K frames) breaks `aggregate_stats` ("all input arrays must have the same shape").
    While writing, stats of such an episode are computed on its frame taken twice: same min/max/mean/std/quantiles,
    the shapes of the N ≥ 2 path; the count stays 1. 0.7.1 still imports `compute_episode_stats` into
    `lerobot.datasets.dataset_writer`, which is what is swapped; measured in `benchmarks/lerobot07_stats.py`,
    asserted in `tests/test_data_stats.py` (drop this when that test's unpatched case stops raising)."""
    import lerobot.datasets.dataset_writer as writer_mod

    original = writer_mod.compute_episode_stats

    def patched(episode_data, features, *args, **kwargs):
        data = dict(episode_data)
        fixed = []
        for key, value in data.items():
            ft = features.get(key, {})
            if ft.get("dtype") not in ("image", "video", "string", "language") and isinstance(value, np.ndarray) \
                    and value.ndim > 2 and value.shape[0] == 1:
                data[key] = np.concatenate([value, value])
                fixed.append(key)
        stats = original(data, features, *args, **kwargs)
        for key in fixed:
            stats[key]["count"] = np.array([1])
        return stats

    writer_mod.compute_episode_stats = patched
    try:
        yield
    finally:
        writer_mod.compute_episode_stats = original


def write_output(cfg: PairsConfig, takeovers: Source, demos: Source | None, plan: Plan, work: Path, cameras,
                 action_dim: int, progress: bool, name: str = "dataset", repo_id: str | None = None) -> Path:
    """Build the dataset of `plan` in `work/<name>` (the held-out side: another name and repo id)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    use_videos = use_videos_for(cfg, takeovers, cameras)
    features = output_features(takeovers, cameras, cfg.scored_steps, action_dim, use_videos)
    dest = work / name
    if dest.exists():
        shutil.rmtree(dest)  # a merge that was interrupted: rebuilt from the per-episode results
    if use_videos:
        quiet_video_encoders()
    ds = LeRobotDataset.create(repo_id or cfg.output.repo_id, takeovers.fps, features, root=dest,
                               robot_type=takeovers.meta.robot_type, use_videos=use_videos)
    total = plan.stats["windows"] + plan.stats["anchors"]
    desc = "writing pairs dataset" if name == "dataset" else f"writing {name.removeprefix('dataset_')} pairs"
    bar = tqdm(total=total, desc=desc, unit="frame", disable=not progress, dynamic_ncols=True)
    by_episode = {ep.episode: ep for ep in takeovers.episodes}
    with single_frame_stats_fix():
        try:
            _write_episodes(cfg, takeovers, demos, plan, work, cameras, action_dim, features, ds, bar, by_episode)
        except BaseException:
            bar.close()
            with contextlib.suppress(Exception):
                ds.finalize()
            raise
        bar.close()
        ds.finalize()
    return dest


def _write_episodes(cfg, takeovers, demos, plan, work, cameras, action_dim, features, ds, bar, by_episode):
    for unit in plan.units:
        data = load_unit(work, unit)
        if data is None:
            raise PairsError(f"The robot chunks of takeover episode {unit.episode} are missing from {work}; "
                             "re-run with --resume.")
        ep = by_episode[unit.episode]
        for i, s in enumerate(unit.starts):
            item = takeovers.item(ep.rows[s], unit.episode, s)
            ds.add_frame(_frame(item, cameras, features, data["human"][i], data["robot"][i], ROLE_PAIR,
                                int(data["seeds"][i]), unit.episode, s))
            bar.update(1)
        ds.save_episode()
    if demos is not None:
        demo_eps = {ep.episode: ep for ep in demos.episodes}
        zeros = np.zeros((cfg.scored_steps, action_dim), dtype=np.float32)
        for episode, starts in plan.anchors.items():
            ep = demo_eps[episode]
            for s in starts:
                item = demos.item(ep.rows[s], episode, s)
                expert = chunk_at(ep.actions, s + cfg.scored_offset, cfg.scored_steps)
                ds.add_frame(_frame(item, cameras, features, expert, zeros,
                                    ROLE_ANCHOR, -1, episode, s))
                bar.update(1)
            ds.save_episode()
