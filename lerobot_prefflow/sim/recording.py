"""Moved (issue 32): the recorders and writers that were here now live in :mod:`lerobot_prefflow.rollout`:

- ``record_demos``, ``expert_video``: :mod:`lerobot_prefflow.rollout.recording` (with ``record_takeovers``);
- ``CAMERAS``, ``INTERVENTION_KEY``, ``dataset_features``, ``obs_to_frame``, ``default_repo_id``,
  ``atomic_dataset``: :mod:`lerobot_prefflow.rollout.dataset`;
- ``tile``, ``save_video``: :mod:`lerobot_prefflow.rollout.video`;
- ``make_env``: :func:`lerobot_prefflow.sim.make_env`.

This module only re-exports them, so that imports naming ``lerobot_prefflow.sim.recording`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.rollout.dataset import (  # noqa: F401
    CAMERAS,
    INTERVENTION_KEY,
    atomic_dataset,
    dataset_features,
    default_repo_id,
    obs_to_frame,
)
from lerobot_prefflow.rollout.recording import _run_and_capture, expert_video, record_demos  # noqa: F401
from lerobot_prefflow.rollout.video import save_video, tile  # noqa: F401
from lerobot_prefflow.sim import make_env  # noqa: F401
