"""Simulated precision-insertion benchmark (MuJoCo + gymnasium) for PreferenceFlow.

Importing this package registers the gym ids ``lerobot_prefflow/<task>`` (task in ethernet, usb, sata,
charger) without importing MuJoCo; the env module is loaded on ``gym.make`` (:func:`make_env`). The LeRobot
``EnvConfig`` (``--env.type=prefflow_insertion``) lives in :mod:`lerobot_prefflow.sim.configuration`.

The env is this package's job: the scene, tasks and splits, the scripted expert, the seed ranges and the gym env.
Beside it, :mod:`lerobot_prefflow.sim.lerobot_robot` is the same env as a LeRobot robot with a scripted
teleoperator (``--robot.type=prefflow_sim``, ``--teleop.type=prefflow_scripted``), and the rollout harness (policy
adapter, episode runners, takeover gate, evaluator, recorders) lives in :mod:`lerobot_prefflow.rollout`. The
modules ``takeovers``, ``evaluation``, ``recording``, ``robot``, ``teleop``, ... here only re-export from there.
"""

from __future__ import annotations

import gymnasium as gym

from lerobot_prefflow.sim.tasks import SPLITS, TASKS

# The namespace is a module whose import registers the ids (importing `lerobot_prefflow` imports this package):
# LeRobot 0.7 builds every env in a worker process from `gym_id` alone and, for an id not yet registered there,
# imports the id's namespace (lerobot/sim/integrations/gym.py, `_make`). gymnasium namespaces cannot hold dots.
GYM_NAMESPACE = "lerobot_prefflow"
DEFAULT_EPISODE_LENGTH = 300  # 10 s at 30 Hz
# Bumped whenever observations, splits or the expert change, so cached benchmark stages are rebuilt.
# 2: the port-detector estimate joined the state (13 dims) and datasets carry exact global quantiles.
# 3: actions and the tip state are in the detector's port frame (10 dims again); episodes start over the port
#    (±5 mm, 15-25 mm up); the deploy split changes only the detector; takeover corrections stay local.
#    The multi-cell splits `demo_cells` / `deploy_cells` came later under new names and left `demo` and `deploy`
#    as they were, so the version stayed 3.
# 4: one observation schema: the state is the simulated robot's 7 values (tip pose and velocity, named
#    `x.pos` ... `z.vel`); the wrist force left the observation (lerobot-rollout cannot pass it), so one base serves
#    prefflow-bench, lerobot-eval and lerobot-rollout.
SIM_VERSION = 4


def gym_id(task: str) -> str:
    return f"{GYM_NAMESPACE}/{task}"


def make_env(task: str, split: str = "demo", image_size: int = 64, episode_length: int | None = None,
             observation_type: str = "pixels_agent_pos"):
    """``gym.make`` of the registered env (TimeLimit included)."""
    kwargs = {"split": split, "image_size": image_size, "observation_type": observation_type}
    if episode_length is not None:
        kwargs["max_episode_steps"] = episode_length
    return gym.make(gym_id(task), **kwargs)


def _register() -> None:
    for task in TASKS:
        if gym_id(task) not in gym.registry:
            gym.register(
                id=gym_id(task),
                entry_point="lerobot_prefflow.sim.env:PrefFlowInsertionEnv",
                max_episode_steps=DEFAULT_EPISODE_LENGTH,
                kwargs={"task": task},
                disable_env_checker=True,
            )


_register()

__all__ = ["GYM_NAMESPACE", "DEFAULT_EPISODE_LENGTH", "SIM_VERSION", "SPLITS", "TASKS", "gym_id", "make_env"]
