"""LeRobot ``EnvConfig`` for Meta-World at a small image size: ``--env.type=prefflow_metaworld``.

LeRobot's ``metaworld`` env type with what it lacks: the image size, passed through to Meta-World's renderer
(LeRobot's always renders 480 x 480, 3-6 steps/s on 2 cores), the renderer's shadow map and multisampling (which,
not the image size, dominate a CPU render: see lerobot_prefflow/metaworld/env.py), and an episode length. Cheap to
import (the policy plugin imports it at LeRobot start-up): no Meta-World, no MuJoCo.

    lerobot-eval --policy.path=<ckpt> --env.type=prefflow_metaworld --env.task=assembly-v3 --env.image_size=64 \
        --eval.n_episodes=10 --eval.batch_size=1
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig, MetaworldEnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_prefflow import metaworld as _mw

ACTION_DIM = 4  # xyz delta + gripper, in [-1, 1]
STATE_DIM = 4  # `agent_pos`: hand xyz + gripper opening (the first 4 of Meta-World's 39)


@EnvConfig.register_subclass("prefflow_metaworld")
@dataclass
class PrefFlowMetaworldEnvConfig(MetaworldEnvConfig):
    """One Meta-World v3 task through LeRobot's ``MetaworldEnv``.

    Args:
        task: a Meta-World v3 task, e.g. ``assembly-v3`` (``metaworld-assembly-v3`` is accepted, as LeRobot does).
        image_size: side of the square camera image (pixels), rendered at that size by Meta-World (16-480).
        episode_length: time limit in control steps (at most Meta-World's 500).
        shadow_size: side of the renderer's shadow map (0: no shadows); Meta-World's own is 4096, 8x slower here.
        offscreen_samples: multisampling of the renderer (0: off); Meta-World's own is 4. 4096 and 4 give LeRobot's
            images.
        camera_name: Meta-World camera (LeRobot's default ``corner2``).
        obs_type: ``pixels_agent_pos`` (default) or ``pixels``, as LeRobot's.
    """

    task: str = "assembly-v3"
    image_size: int = 64
    episode_length: int = _mw.MAX_EPISODE_STEPS
    camera_name: str = "corner2"
    shadow_size: int = _mw.DEFAULT_SHADOW_SIZE
    offscreen_samples: int = _mw.DEFAULT_OFFSCREEN_SAMPLES
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}
    )

    def __post_init__(self):
        super().__post_init__()  # LeRobot's obs_type check
        self.task = _mw.canonical_task(self.task)
        if not 16 <= self.image_size <= _mw.MAX_IMAGE_SIZE:
            raise ValueError(f"--env.image_size={self.image_size}: use 16 to {_mw.MAX_IMAGE_SIZE} pixels (default 64)")
        if not 1 <= self.episode_length <= _mw.MAX_EPISODE_STEPS:
            raise ValueError(f"--env.episode_length={self.episode_length}: use 1 to {_mw.MAX_EPISODE_STEPS} "
                             "(Meta-World stops stepping at 500)")
        if self.shadow_size < 0 or self.offscreen_samples < 0:
            raise ValueError(f"--env.shadow_size={self.shadow_size} --env.offscreen_samples={self.offscreen_samples}: "
                             "use >= 0 (0 turns them off; Meta-World's own are 4096 and 4)")
        _mw.check_installed()  # here, so that lerobot-eval fails before it loads a policy
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)),
        }
        if self.obs_type == "pixels_agent_pos":
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))

    @property
    def package_name(self) -> str:
        return _mw.GYM_NAMESPACE  # imported in each env worker; registers the gym id

    @property
    def gym_id(self) -> str:
        return _mw.GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            **super().gym_kwargs,  # obs_type, render_mode
            "task": self.task,
            "camera_name": self.camera_name,
            "observation_width": self.image_size,
            "observation_height": self.image_size,
            "max_episode_steps": self.episode_length,
            "shadow_size": self.shadow_size,
            "offscreen_samples": self.offscreen_samples,
        }

    def sim_settings(self) -> dict[str, Any]:
        """A gym env (our subclass of LeRobot's ``MetaworldEnv``) with LeRobot's Meta-World names, rate and robot,
        the task's instruction as the prompt, and the shapes, which LeRobot checks against the first observation."""
        # LeRobot's own Meta-World settings live in a module that imports Meta-World: loaded only to build the env.
        from lerobot.sim.integrations.metaworld import sim_settings as metaworld_settings

        settings = EnvConfig.sim_settings(self)  # the gym settings; MetaworldEnvConfig's would build LeRobot's env
        lerobot = metaworld_settings(self.task)
        settings.update(fps=self.fps, control_mode=lerobot["control_mode"], robot_type=lerobot["robot_type"],
                        action_names=lerobot["action_names"],
                        state_names=lerobot["state_names"] if self.obs_type == "pixels_agent_pos" else ())
        settings["semantics"] = f"{self.type}-{lerobot['control_mode']}-v1"
        settings["kwargs"]["instruction"] = _mw.task_description(self.task)
        shapes = {OBS_IMAGE: (self.image_size, self.image_size, 3), ACTION: (ACTION_DIM,)}
        if self.obs_type == "pixels_agent_pos":
            shapes[OBS_STATE] = (STATE_DIM,)
        settings["features"] = shapes
        return settings
