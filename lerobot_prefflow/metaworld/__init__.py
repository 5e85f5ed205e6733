"""Meta-World through LeRobot's own ``metaworld`` env, at a small image size (``--env.type=prefflow_metaworld``).

Importing this package is cheap (gymnasium and LeRobot's task table only, never Meta-World or MuJoCo): it registers
the gym id ``lerobot_prefflow/metaworld`` and gives the task names. The env (:mod:`.env`), the scripted expert and
the takeover handler (:mod:`.expert`) import Meta-World; the LeRobot ``EnvConfig`` is in :mod:`.configuration`.
"""

from __future__ import annotations

import importlib.metadata
import importlib.resources
import importlib.util
import json
from functools import cache

import gymnasium as gym

# A module whose import registers the id, as LeRobot's gym integration needs (see lerobot_prefflow/sim/__init__.py):
# importing `lerobot_prefflow` imports the env config, which imports this package.
GYM_NAMESPACE = "lerobot_prefflow"
GYM_ID = f"{GYM_NAMESPACE}/metaworld"
MAX_EPISODE_STEPS = 500  # Meta-World's `max_path_length`: its envs refuse to step further
# Meta-World's renderer keeps an off-screen buffer of at least 480 x 480 (gymnasium's MujocoEnv); larger images
# would need the model's buffer resized too.
MAX_IMAGE_SIZE = 480
DEFAULT_SHADOW_SIZE = 512  # Meta-World's XML: 4096 (see env.py for why smaller)
DEFAULT_OFFSCREEN_SAMPLES = 0  # Meta-World's XML: 4
EXTRA_INSTALL = "pip install -e '.[metaworld]'"
# LeRobot 0.7.1 pins metaworld==3.0.0, whose `reset_mocap_welds` writes 11 numbers into `eq_data`, which has 12 from
# mujoco 3.17 on (measured: 3.8.0-3.16.0 build every env, 3.17.0 and 4.x raise "could not broadcast ... (11,) into
# shape (12,)").
METAWORLD_VERSION = "3.0.0"
MUJOCO_PIN = "mujoco>=3.8,<3.17"
_MUJOCO_BREAKS_AT = (3, 17)


@cache
def _lerobot_table() -> dict:
    # LeRobot's own task table (what its `MetaworldEnv` accepts), read without importing Meta-World.
    path = importlib.resources.files("lerobot.sim.integrations").joinpath("metaworld_config.json")
    return json.loads(path.read_text())


def tasks() -> tuple[str, ...]:
    """Every Meta-World v3 task LeRobot's env and scripted-expert table know (50), sorted."""
    table = _lerobot_table()
    return tuple(sorted(set(table["TASK_DESCRIPTIONS"]) & set(table["TASK_POLICY_MAPPING"])))


def task_description(task: str) -> str:
    """The language instruction LeRobot gives a policy for ``task``."""
    return _lerobot_table()["TASK_DESCRIPTIONS"][canonical_task(task)]


def canonical_task(task: str | None) -> str:
    """``task`` as LeRobot's env names it (``metaworld-`` prefix dropped, as LeRobot does), or a ValueError listing
    the valid names."""
    name = (task or "").strip()
    name = name.removeprefix("metaworld-")
    if name in tasks():
        return name
    groups = _lerobot_table()["DIFFICULTY_TO_TASKS"]
    hint = ""
    if name in groups:
        hint = f" ({name!r} is a difficulty group; this env runs one task, e.g. {groups[name][0]!r})"
    elif "," in name:
        hint = " (this env runs one task at a time)"
    raise ValueError(f"--env.task={task!r} is not a Meta-World v3 task{hint}; use one of: {', '.join(tasks())}")


def check_installed() -> None:
    """Raise, naming the fix, unless Meta-World and a MuJoCo it can build its envs on are installed.

    Reads package metadata only (no MuJoCo import), so it runs before any work starts.
    """
    for module in ("metaworld", "mujoco"):
        try:
            found = importlib.util.find_spec(module) is not None
        except ValueError:  # `sys.modules[module] = None`: blocked, as good as missing
            found = False
        if not found:
            raise ImportError(f"{module} is not installed; prefflow_metaworld needs it: {EXTRA_INSTALL} "
                              f"(metaworld=={METAWORLD_VERSION} with {MUJOCO_PIN})")
    problem = version_problem(importlib.metadata.version("metaworld"), importlib.metadata.version("mujoco"))
    if problem:
        raise RuntimeError(problem)


def is_installed() -> bool:
    """`check_installed` as a yes/no, for code (and tests) that skip Meta-World when it is absent."""
    try:
        check_installed()
    except (ImportError, RuntimeError):
        return False
    return True


def version_problem(metaworld_version: str, mujoco_version: str) -> str | None:
    """Why this Meta-World cannot build its envs on this MuJoCo, with the fix; None when it can."""
    major_minor = tuple(int(p) for p in mujoco_version.split(".")[:2] if p.isdigit())
    if metaworld_version.startswith("3.0.") and major_minor >= _MUJOCO_BREAKS_AT:
        return (f"metaworld {metaworld_version} cannot build its envs on mujoco {mujoco_version} ('eq_data' changed "
                f"shape in mujoco 3.17): install the pinned MuJoCo, pip install '{MUJOCO_PIN}', or {EXTRA_INSTALL}")
    return None


def _register() -> None:
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="lerobot_prefflow.metaworld.env:PrefFlowMetaworldEnv",
                     max_episode_steps=MAX_EPISODE_STEPS, disable_env_checker=True)


_register()

__all__ = ["DEFAULT_OFFSCREEN_SAMPLES", "DEFAULT_SHADOW_SIZE", "EXTRA_INSTALL", "GYM_ID", "MAX_EPISODE_STEPS",
           "MAX_IMAGE_SIZE", "MUJOCO_PIN", "canonical_task", "check_installed", "is_installed",
           "task_description", "tasks", "version_problem"]
