"""Moved (issue 32): the batched evaluator ``evaluate_batched`` now lives in :mod:`lerobot_prefflow.rollout.evaluation`
(beside the one-at-a-time ``evaluate``), and its episode runner ``run_episode_wave`` in
:mod:`lerobot_prefflow.rollout.episodes`.

This module only re-exports them (and the names it used to import), so that imports naming
``lerobot_prefflow.sim.evaluation`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.rollout.episodes import EpisodeStats, run_episode_wave, summarize  # noqa: F401
from lerobot_prefflow.rollout.evaluation import evaluate_batched  # noqa: F401
from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter  # noqa: F401
