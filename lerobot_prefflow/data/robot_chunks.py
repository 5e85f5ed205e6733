"""Batched, seeded sampling of robot chunks from the frozen base, presented exactly as lerobot-train presents data.

For a batch of dataset items (`LeRobotDataset(..., return_uint8=True)[i]`, as lerobot-train's `make_dataset`
opens datasets), the sampler

1. collates them with torch's `default_collate` (lerobot-train's DataLoader),
2. turns uint8 cameras into float / 255 (lerobot-train's loop, `lerobot_train.py` before `preprocessor(batch)`),
3. runs the base's own saved preprocessor (`policy_preprocessor.json`: its normaliser, prompt tokenizer, device),
4. calls `base.predict_action_chunk(batch, noise=noise)` with one noise tensor per pair drawn from a CPU
   `torch.Generator` seeded with the pair's seed (so the noise of a pair never depends on the batch),
5. keeps the first K steps and maps them back to action units with the base's own saved postprocessor.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from lerobot.configs import FeatureType
from lerobot.utils.constants import ACTION, OBS_STATE

from ..base import (
    BASE_WEIGHTS,
    ResolvedBase,
    fingerprint_weights,
    load_base_processors,
    load_frozen_base,
    resolve_base,
)


class IncompatibleBaseError(ValueError):
    """The takeover/demo dataset cannot be fed to the base policy (action dim, state dim, cameras or fps)."""


def base_fps(resolved: ResolvedBase) -> int | None:
    """The control rate the base was trained at, when its folder says so (train_config.json's env fps)."""
    path = resolved.path / "train_config.json"
    if not path.is_file():
        return None
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    env = cfg.get("env") or {}
    fps = env.get("fps") if isinstance(env, dict) else None
    return int(fps) if fps else None


def check_base_compatible(base_config, features: dict, fps: int, dataset_name: str,
                          expected_fps: int | None = None) -> list[str]:
    """Raise IncompatibleBaseError if the dataset's action/state/cameras/fps do not fit the base.

    Returns the base's camera keys (the cameras the output dataset keeps).
    """
    problems = []
    action_feature = base_config.output_features.get(ACTION)
    if ACTION not in features:
        problems.append(f"it has no `{ACTION}` column")
    elif action_feature is not None and tuple(features[ACTION]["shape"]) != tuple(action_feature.shape):
        problems.append(f"its action dimension is {tuple(features[ACTION]['shape'])} but the base predicts "
                        f"{tuple(action_feature.shape)}")
    else:
        # A base trained by lerobot-train records its dataset's action names (`action_feature_names`, pi05), so an
        # action space of the same size but another meaning (joint targets against end-effector deltas) shows.
        base_names = getattr(base_config, "action_feature_names", None)
        names = features[ACTION].get("names")
        if base_names and names and list(names) != list(base_names):
            problems.append(f"its actions are {list(names)} but the base acts on {list(base_names)} "
                            "(another action space)")
    state_feature = base_config.input_features.get(OBS_STATE)
    if state_feature is not None:
        if OBS_STATE not in features:
            problems.append(f"it has no `{OBS_STATE}` but the base reads one of shape {tuple(state_feature.shape)}")
        elif tuple(features[OBS_STATE]["shape"]) != tuple(state_feature.shape):
            problems.append(f"its `{OBS_STATE}` has shape {tuple(features[OBS_STATE]['shape'])} but the base reads "
                            f"{tuple(state_feature.shape)}")
    cameras = [k for k, f in base_config.input_features.items() if f.type == FeatureType.VISUAL]
    have = sorted(k for k, f in features.items() if f["dtype"] in ("image", "video"))
    missing = [c for c in cameras if c not in have]
    if missing:
        problems.append(f"the base reads cameras {cameras} but the dataset has {have} (missing {missing})")
    if expected_fps is not None and int(fps) != int(expected_fps):
        problems.append(f"it is recorded at {fps} fps but the base runs at {expected_fps} fps")
    if problems:
        raise IncompatibleBaseError(
            f"{dataset_name} cannot be fed to the base policy: " + "; ".join(problems) + ". Record with the robot "
            "and cameras the base was trained on (rename cameras with `lerobot-edit-dataset` if only the names "
            "differ), or pass the matching base with `--policy.path`."
        )
    return cameras


def seeded_noise(seeds: Sequence[int], chunk_size: int, max_action_dim: int) -> torch.Tensor:
    """(B, chunk, max_action_dim) float32 standard normal noise, row i drawn from a generator seeded seeds[i]."""
    rows = []
    for seed in seeds:
        g = torch.Generator(device="cpu").manual_seed(int(seed))
        rows.append(torch.randn((chunk_size, max_action_dim), generator=g, dtype=torch.float32))
    return torch.stack(rows)


class RobotChunkSampler:
    """The frozen base with its own processors; `sample(items, seeds, k)` → (B, K, A) float32 action units."""

    def __init__(self, path: str, revision: str | None = None, device: str | None = None):
        self.resolved = resolve_base(path, revision)
        self.policy = load_frozen_base(self.resolved, device=device)
        self.config = self.policy.config
        self.device = torch.device(self.config.device)
        self.preprocessor, self.postprocessor = load_base_processors(self.resolved)
        # Run the base's processors on the same device as the base.
        from lerobot.processor import DeviceProcessorStep

        for step in self.preprocessor.steps:
            if isinstance(step, DeviceProcessorStep):
                step.device = str(self.device)
                step.__post_init__()
        self.fingerprint = fingerprint_weights(self.resolved.path / BASE_WEIGHTS)
        self.chunk_size = int(self.config.chunk_size)
        self.max_action_dim = int(self.config.max_action_dim)
        self.action_dim = int(self.config.output_features[ACTION].shape[0])

    def present(self, items: Sequence[dict], camera_keys: Sequence[str]) -> dict:
        """The batch lerobot-train would hand to the base's preprocessor."""
        batch = default_collate(list(items))
        for key in camera_keys:
            if key in batch and batch[key].dtype == torch.uint8:
                batch[key] = batch[key].to(dtype=torch.float32) / 255.0
        return batch

    @torch.no_grad()
    def sample(self, items: Sequence[dict], seeds: Sequence[int], k: int, camera_keys: Sequence[str],
               offset: int = 0) -> np.ndarray:
        """Steps [offset, offset + k) of one seeded base chunk per item, (B, k, A) in action units."""
        if offset + k > self.chunk_size:
            raise ValueError(f"`--scored_offset` + K = {offset} + {k} exceeds the base's chunk_size={self.chunk_size}; "
                             f"use `--scored_offset` + `--scored_steps` ≤ {self.chunk_size}.")
        batch = self.preprocessor(self.present(items, camera_keys))
        noise = seeded_noise(seeds, self.chunk_size, self.max_action_dim).to(self.device)
        actions = self.policy.predict_action_chunk(batch, noise=noise)[:, offset:offset + k]
        actions = self.postprocessor(actions)
        return actions.detach().to("cpu", torch.float32).numpy()


def describe_base(sampler: RobotChunkSampler) -> dict:
    return {"path": str(sampler.resolved.reference), "revision": sampler.resolved.revision,
            "type": sampler.config.type, "fingerprint": sampler.fingerprint,
            "chunk_size": sampler.chunk_size, "action_dim": sampler.action_dim,
            "local_path": str(Path(sampler.resolved.path))}
