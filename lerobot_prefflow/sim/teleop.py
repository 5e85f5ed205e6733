"""Moved (issue 32): the scripted teleoperator ``PrefflowScriptedTeleop``
now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.teleop`.

This module only re-exports it, so that imports naming ``lerobot_prefflow.sim.teleop`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.sim.lerobot_robot.teleop import PrefflowScriptedTeleop  # noqa: F401
