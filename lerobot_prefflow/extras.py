"""Optional dependencies, installed with extras as LeRobot does it: `[sim]` (MuJoCo) and `[bench]` (plots)."""

from __future__ import annotations

import importlib
from types import ModuleType


def require_extra(module: str, extra: str, purpose: str) -> ModuleType:
    """Import `module`, or say which extra of this package installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{purpose} needs `{module}`, which is not installed. Install it with "
                          f"`pip install 'lerobot_policy_prefflow[{extra}]'`.") from err
