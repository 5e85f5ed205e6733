"""Moved (issue 32): the simulated robot ``PrefflowSimRobot``
now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.robot`.

This module only re-exports it, so that imports naming ``lerobot_prefflow.sim.robot`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.sim.lerobot_robot.robot import (  # noqa: F401
    ACTION_KEYS,
    STATE_KEYS,
    EpisodeResults,
    PrefflowSimRobot,
    seed_policy_noise,
)
