"""Moved (issue 32): the simulation a robot and its teleoperator share
now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.session`.

This module only re-exports it, so that imports naming ``lerobot_prefflow.sim.session`` keep working.
"""

from __future__ import annotations

from lerobot_prefflow.sim.lerobot_robot.session import (  # noqa: F401
    _REGISTRY,
    _REGISTRY_LOCK,
    EpisodeState,
    SessionObserver,
    SessionTally,
    SimSession,
    get_session,
    release_session,
)
