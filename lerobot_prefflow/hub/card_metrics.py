"""Validation metrics for the model card: which pairs dataset (held-out episodes if any), computed best effort."""

from __future__ import annotations

import logging
import math
import os

logger = logging.getLogger(__name__)

DEFAULT_METRIC_FRAMES = 512


def metrics_dataset(repo_id: str, root: str | None = None, episodes: list[int] | None = None,
                    revision: str | None = None, eval_split: float = 0.0):
    """The pairs dataset to compute card metrics on, and a label for it.

    With `eval_split` > 0 these are the episodes lerobot-train held out (its rule: the last ceil(n · split)
    episodes of each task); otherwise the given episodes (or all), which the scorer may have been trained on.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    kwargs = {"root": root, "revision": revision, "return_uint8": True}
    split = "all episodes (training data)" if episodes is None else f"episodes {episodes}"
    if eval_split and eval_split > 0:
        full = LeRobotDataset(repo_id, episodes=episodes, **kwargs)
        base_episodes = full.episodes if full.episodes is not None else list(range(full.num_episodes))
        tasks = full.meta.episodes["tasks"]
        by_task: dict[str, list[int]] = {}
        for ep in base_episodes:
            by_task.setdefault(tasks[ep][0] if tasks[ep] else "", []).append(ep)
        episodes = [ep for eps in by_task.values() for ep in eps[len(eps) - math.ceil(len(eps) * eval_split):]]
        split = f"{len(episodes)} held-out episodes (eval_split={eval_split})"
    return LeRobotDataset(repo_id, episodes=episodes, **kwargs), split


def metric_frames() -> int:
    return int(os.environ.get("PREFFLOW_CARD_METRIC_FRAMES", DEFAULT_METRIC_FRAMES))


def compute_card_metrics(policy, preprocessor, repo_id, root=None, episodes=None, revision=None,
                          eval_split=0.0, max_frames=None) -> dict | None:
    """Best effort: a push never fails because metrics could not be computed (the card then says so)."""
    max_frames = metric_frames() if max_frames is None else max_frames
    if max_frames <= 0 or not repo_id:
        return None
    try:
        dataset, split = metrics_dataset(repo_id, root, episodes, revision, eval_split)
        metrics = policy.validation_metrics(preprocessor, dataset, max_frames=max_frames)
    except Exception as err:  # noqa: BLE001
        logger.warning("prefflow: validation metrics for the model card failed (%s: %s); the card will omit them.",
                       type(err).__name__, err)
        return None
    metrics.update(dataset_repo_id=repo_id, split=split)
    logger.info("prefflow: card metrics on %s: %s", split, metrics)
    return metrics
