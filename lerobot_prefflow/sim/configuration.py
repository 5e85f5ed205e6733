"""LeRobot ``EnvConfig`` for the insertion benchmark: ``--env.type=prefflow_insertion``.

This module must stay cheap to import (the policy plugin imports it at LeRobot start-up): it imports LeRobot's
config classes and :mod:`lerobot_prefflow.sim` (gymnasium only), never MuJoCo. The env itself is built on
``gym.make`` inside each (vector-env) worker.

    lerobot-eval --policy.path=<ckpt> --env.type=prefflow_insertion --env.task=usb --env.split=deploy \
        --eval.n_episodes=50 --seed=300000
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

import lerobot_prefflow.sim as _sim  # registers the gym ids (gymnasium only)
from lerobot_prefflow.sim.tasks import ACTION_NAMES, SPLITS, STATE_NAMES, TASKS, get_split, get_task

CAMERAS = ("wrist", "front", "side")
STATE_DIM = len(STATE_NAMES)
ACTION_DIM = len(ACTION_NAMES)


@EnvConfig.register_subclass("prefflow_insertion")
@dataclass
class PrefFlowInsertionEnvConfig(EnvConfig):
    """Simulated precision insertion (MuJoCo).

    Args:
        task: connector, one of ethernet | usb | sata | charger.
        fps: control rate; fixed by the simulation at 30 Hz.
        episode_length: time limit in control steps (gym ``max_episode_steps``).
        image_size: side of the square camera images (pixels) for the wrist, front and side cameras.
        split: ``demo`` (the nominal distribution the demos come from), ``deploy`` (the same cell with a biased
            port detector), or sim v4's multi-cell ``demo_cells`` / ``deploy_cells`` (four looks of the bench,
            each with its own detector bias at deploy); see lerobot_prefflow/sim/README.md.
        cell: multi-cell splits only: run every episode in this cell (default: each episode draws one).
        obs_type: ``pixels_agent_pos`` (default) or ``agent_pos`` (state only, no rendering).
    """

    task: str | None = "usb"
    fps: int = 30
    episode_length: int = _sim.DEFAULT_EPISODE_LENGTH
    image_size: int = 64
    split: str = "demo"
    cell: str | None = None
    obs_type: str = "pixels_agent_pos"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            **{f"pixels/{cam}": f"{OBS_IMAGES}.{cam}" for cam in CAMERAS},
        }
    )

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"--env.task={self.task!r} is not a prefflow_insertion task; use one of {', '.join(TASKS)}")
        if self.split not in SPLITS:
            raise ValueError(f"--env.split={self.split!r} is unknown; use one of {', '.join(SPLITS)}")
        if self.cell is not None:
            get_split(self.split).get_cell(self.cell)  # raises, naming the valid cells
        if self.fps != 30:
            raise ValueError(f"--env.fps={self.fps}: the simulation runs at 30 Hz; leave --env.fps at 30")
        if self.obs_type not in ("pixels_agent_pos", "agent_pos"):
            raise ValueError(f"--env.obs_type={self.obs_type!r}; use pixels_agent_pos or agent_pos")
        if self.image_size < 16:
            raise ValueError(f"--env.image_size={self.image_size} is too small; use >= 16 (default 64)")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        }
        if self.obs_type == "pixels_agent_pos":
            for cam in CAMERAS:
                self.features[f"pixels/{cam}"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
                )

    @property
    def package_name(self) -> str:
        # The module whose import registers the gym ids; LeRobot imports it in each env worker (`gym_id`'s namespace).
        return _sim.GYM_NAMESPACE

    @property
    def gym_id(self) -> str:
        return _sim.gym_id(self.task)

    def sim_settings(self) -> dict:
        """LeRobot 0.7's description of the simulator (`lerobot.envs.make_env` builds the env from it): a gym env, with
        absolute tip targets as actions (`position`, not the default `delta`) and named state and action
        components, which LeRobot's env descriptor carries into datasets and into `--robot.type=sim`."""
        settings = super().sim_settings()
        settings.update(control_mode="position", semantics=f"{self.type}-position-v1",
                        state_names=STATE_NAMES, action_names=ACTION_NAMES)
        # The language prompt: LeRobot reads `task_description` off the gym.make wrapper, which does not forward
        # attributes to our env, so without this the prompt would be the task's name ("usb").
        settings["kwargs"]["instruction"] = get_task(self.task).description
        return settings

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {
            "split": self.split,
            "image_size": self.image_size,
            "observation_type": self.obs_type,
            "max_episode_steps": self.episode_length,
        }
        if self.cell is not None:
            kwargs["cell"] = self.cell
        return kwargs
