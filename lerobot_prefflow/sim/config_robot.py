"""Moved (issue 32): the ``RobotConfig`` of ``--robot.type=prefflow_sim``
now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.config_robot`.

This module only re-exports it, so that imports naming ``lerobot_prefflow.sim.config_robot`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.sim.lerobot_robot.config_robot import (  # noqa: F401
    DEFAULT_SIM_ID,
    ROBOT_TYPE,
    SIM_CAMERAS,
    PrefflowSimRobotConfig,
)
