"""Moved (issue 32): the scripted human's decisions, ``ScriptedHuman``
now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.human`.

This module only re-exports it, so that imports naming ``lerobot_prefflow.sim.human`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.sim.lerobot_robot.human import ENGAGED_ALIGN_SLACK, MODES, ScriptedHuman  # noqa: F401
