"""Derived datasets the baselines train on, written with LeRobot's own API from recorded datasets.

- `intervention_bc_dataset`: each contiguous takeover segment becomes one episode of human actions, so Intervention
  BC fine-tunes the base on exactly the windows PreferenceFlow learns from (optionally followed by the demos).
- `outcome_dataset`: every frame with a complete K-step chunk from failed base rollouts (label 0) and expert demos
  (label 1), in the pairs schema with role 3, for the QGF critic.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from ..data.schema import (
    HUMAN_CHUNK,
    OUTCOME,
    ROBOT_CHUNK,
    ROLE,
    ROLE_OUTCOME,
    SEED,
    SOURCE_EPISODE,
    SOURCE_FRAME,
    pair_features,
)


def _open(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{Path(root).name}", root=root)


def _episode_ranges(ds) -> list[tuple[int, int]]:
    episodes = ds.meta.episodes
    return [(int(episodes[i]["dataset_from_index"]), int(episodes[i]["dataset_to_index"]))
            for i in range(len(episodes))]


def _frame(ds, index: int, camera_keys: list[str]) -> dict:
    """A dataset item as an `add_frame` dict (HWC uint8 images)."""
    item = ds[index]
    frame = {key: (item[key].permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
             for key in camera_keys}
    frame["observation.state"] = item["observation.state"].numpy().astype(np.float32)
    frame["action"] = item["action"].numpy().astype(np.float32)
    frame["task"] = item["task"]
    return frame


def _base_features(ds) -> dict:
    features = {}
    for key, spec in ds.meta.features.items():
        if key.startswith("observation.images."):
            features[key] = {"dtype": "image", "shape": tuple(spec["shape"]), "names": spec["names"]}
        elif key in ("observation.state", "action"):
            features[key] = {"dtype": spec["dtype"], "shape": tuple(spec["shape"]), "names": spec["names"]}
    return features


def _create(out: Path, features: dict, fps: int):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if out.exists():
        shutil.rmtree(out)
    return LeRobotDataset.create(f"local/{out.name}", fps, features, root=out, use_videos=False)


def intervention_bc_dataset(takeovers_root: Path, out: Path, stats_from: Path | None = None,
                            min_length: int = 2, intervention_key: str = "intervention",
                            mix_demos: Path | None = None) -> dict:
    """One episode per takeover segment. `stats_from` (the demos) keeps the base's normalisation unchanged.

    `mix_demos`: every demo episode follows the segments (fine-tuning on takeovers alone forgets how to approach
    and descend, which the takeover windows rarely show); the info states the mix in episodes and frames.
    """
    src = _open(takeovers_root)
    cams = list(src.meta.camera_keys)
    flags = np.asarray(src.hf_dataset[intervention_key]).reshape(-1).astype(bool)
    dst = _create(out, _base_features(src), src.meta.fps)
    segments = 0
    for start, stop in _episode_ranges(src):
        run: list[int] = []
        for i in list(range(start, stop)) + [None]:
            if i is not None and flags[i]:
                run.append(i)
                continue
            if len(run) >= min_length:
                for j in run:
                    dst.add_frame(_frame(src, j, cams))
                dst.save_episode()
                segments += 1
            run = []
    if segments == 0:
        raise ValueError(f"{takeovers_root} has no takeover segment of ≥ {min_length} frames.")
    takeover_frames = dst.meta.total_frames
    demo_episodes = 0
    if mix_demos is not None:
        demos = _open(mix_demos)
        demo_cams = list(demos.meta.camera_keys)
        if demo_cams != cams:
            raise ValueError(f"the demos' cameras {demo_cams} differ from the takeovers' {cams}")
        for start, stop in _episode_ranges(demos):
            for j in range(start, stop):
                dst.add_frame(_frame(demos, j, cams))
            dst.save_episode()
            demo_episodes += 1
    dst.finalize()
    if stats_from is not None:
        shutil.copy(Path(stats_from) / "meta" / "stats.json", out / "meta" / "stats.json")
    return {"segments": segments, "frames": dst.meta.total_frames, "takeover_frames": takeover_frames,
            "demo_episodes": demo_episodes, "demo_frames": dst.meta.total_frames - takeover_frames}


def outcome_dataset(sources: Iterable[tuple[Path, float, list[int] | None]], out: Path, scored_steps: int,
                    stride: int = 2) -> dict:
    """Frames with a complete K-step chunk from each `(root, label, episodes or None)` source, role 3."""
    sources = list(sources)
    first = _open(sources[0][0])
    action_dim = first.meta.features["action"]["shape"][0]
    features = _base_features(first) | pair_features(scored_steps, action_dim)
    features[OUTCOME] = {"dtype": "float32", "shape": (1,), "names": None}
    dst = _create(out, features, first.meta.fps)
    counts = {0.0: 0, 1.0: 0}
    for root, label, keep in sources:
        src = _open(root)
        cams = list(src.meta.camera_keys)
        actions = np.asarray(src.hf_dataset["action"], dtype=np.float32)
        for ep, (start, stop) in enumerate(_episode_ranges(src)):
            if keep is not None and ep not in keep:
                continue
            rows = list(range(start, stop - scored_steps + 1, stride))
            for i in rows:
                frame = _frame(src, i, cams)
                frame.update({
                    HUMAN_CHUNK: actions[i:i + scored_steps],
                    ROBOT_CHUNK: np.zeros((scored_steps, action_dim), np.float32),
                    ROLE: np.array([ROLE_OUTCOME], np.float32),
                    OUTCOME: np.array([label], np.float32),
                    SEED: np.array([0], np.int64),
                    SOURCE_EPISODE: np.array([ep], np.int64),
                    SOURCE_FRAME: np.array([i - start], np.int64),
                })
                dst.add_frame(frame)
            if rows:
                dst.save_episode()
                counts[label] += len(rows)
    dst.finalize()
    return {"successes": counts[1.0], "failures": counts[0.0]}
