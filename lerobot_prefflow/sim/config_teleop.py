"""Moved (issue 32): the ``TeleoperatorConfig`` of ``--teleop.type=prefflow_scripted``
now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.config_teleop`.

This module only re-exports it, so that imports naming ``lerobot_prefflow.sim.config_teleop`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.sim.lerobot_robot.config_teleop import TELEOP_TYPE, PrefflowScriptedTeleopConfig  # noqa: F401
