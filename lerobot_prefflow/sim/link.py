"""Moved (issue 32): the scripted human's link to its keyboard half
now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.link`.

This module only re-exports it, so that imports naming ``lerobot_prefflow.sim.link`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.sim.lerobot_robot.link import (  # noqa: F401
    HUMAN_FILE,
    KEYBOARD_FILE,
    JsonlTail,
    JsonlWriter,
    _jsonable,
    read_all,
)
