"""Optional dependencies, installed with extras as LeRobot does it: `[sim]` (MuJoCo) and `[bench]` (plots)."""

from __future__ import annotations

import importlib
import os
from types import ModuleType


def headless_rendering() -> None:
    """Call before MuJoCo is imported: render off-screen with EGL unless `MUJOCO_GL` names another backend, and let
    PyOpenGL use the same one (MuJoCo and PyOpenGL read these variables once, at import)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def require_extra(module: str, extra: str, purpose: str) -> ModuleType:
    """Import `module`, or say which extra of this package installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{purpose} needs `{module}`, which is not installed. Install it with "
                          f"`pip install 'lerobot_policy_prefflow[{extra}]'`.") from err
