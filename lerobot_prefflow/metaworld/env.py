"""LeRobot's ``MetaworldEnv``, rendering at the size it declares, and holding Meta-World's raw 39-D state.

LeRobot 0.7.1's ``MetaworldEnv._ensure_env`` builds the Meta-World env without its ``width`` / ``height``, so the
images are always 480 x 480 whatever ``observation_width`` / ``observation_height`` say (and the declared
observation space disagrees with them). This subclass lets LeRobot build the env as it does, then gives the
renderer the declared size before anything is rendered. Everything else (task table, seeding, camera, success,
the observation layout) is LeRobot's.

A small image alone is not much faster on a CPU (software OpenGL): Meta-World's scene asks for a 4096 x 4096
shadow map and 4x multisampling, whose cost does not shrink with the image (measured on 2 busy cores, assembly-v3,
rendered steps/s: 480 px as LeRobot renders 2.6-5.2; 64 px 8.5-8.7; 64 px with a 512 shadow map and no
multisampling 23-30). So ``shadow_size`` and ``offscreen_samples`` default to that; 4096 and 4 render as LeRobot does.
"""

from __future__ import annotations

from lerobot_prefflow.extras import headless_rendering

headless_rendering()  # before gymnasium's Meta-World envs import MuJoCo

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from lerobot_prefflow.metaworld import (  # noqa: E402
    DEFAULT_OFFSCREEN_SAMPLES,
    DEFAULT_SHADOW_SIZE,
    GYM_ID,
    MAX_EPISODE_STEPS,
    MAX_IMAGE_SIZE,
    canonical_task,
    check_installed,
)

check_installed()  # before importing Meta-World: a missing extra or an unbuildable MuJoCo, named with its fix

from lerobot.sim.integrations.metaworld import MetaworldEnv  # noqa: E402  (imports metaworld)


class PrefFlowMetaworldEnv(MetaworldEnv):
    """One Meta-World v3 task, as LeRobot's env, with images of ``observation_width`` x ``observation_height``.

    ``raw_state`` is Meta-World's 39-D observation after the last ``reset`` / ``step`` (LeRobot's observation keeps
    only its first 4 numbers as ``agent_pos``); the scripted expert reads it.
    """

    def __init__(self, task: str, observation_width: int = 64, observation_height: int = 64,
                 shadow_size: int = DEFAULT_SHADOW_SIZE, offscreen_samples: int = DEFAULT_OFFSCREEN_SAMPLES, **kwargs):
        task = canonical_task(task)
        for name, size in (("observation_width", observation_width), ("observation_height", observation_height)):
            if not 16 <= size <= MAX_IMAGE_SIZE:
                raise ValueError(f"{name}={size}: use 16 to {MAX_IMAGE_SIZE} pixels")
        if shadow_size < 0 or offscreen_samples < 0:
            raise ValueError(f"shadow_size={shadow_size}, offscreen_samples={offscreen_samples}: use >= 0 "
                             "(0 turns shadows / multisampling off; Meta-World's own are 4096 and 4)")
        super().__init__(task=task, observation_width=observation_width, observation_height=observation_height,
                         **kwargs)
        self.shadow_size, self.offscreen_samples = shadow_size, offscreen_samples
        self.raw_state: np.ndarray | None = None

    def _ensure_env(self) -> None:
        built = self._env is not None
        super()._ensure_env()
        if built:
            return
        renderer = self._env.mujoco_renderer
        if renderer.viewer is not None:  # a viewer keeps the size it was made with
            raise RuntimeError("Meta-World rendered before its image size was set; this env cannot resize it")
        # Meta-World's own constructor arguments `width` / `height` end up here (gymnasium's MujocoEnv).
        self._env.width = renderer.width = self.observation_width
        self._env.height = renderer.height = self.observation_height
        # Read when the GL context is made, on the first render.
        quality = self._env.model.vis.quality
        quality.shadowsize, quality.offsamples = self.shadow_size, self.offscreen_samples

    def _format_raw_obs(self, raw_obs: np.ndarray):
        self.raw_state = np.array(raw_obs, dtype=np.float64, copy=True)
        return super()._format_raw_obs(raw_obs)


def make_env(task: str, image_size: int = 64, episode_length: int = MAX_EPISODE_STEPS, **kwargs):
    """The env ``--env.type=prefflow_metaworld`` runs, as a plain gym env, with the config's defaults; ``kwargs``
    (``obs_type``, ``camera_name``, ``shadow_size``, ``offscreen_samples``) go to :class:`PrefFlowMetaworldEnv`."""
    from lerobot_prefflow.metaworld.configuration import PrefFlowMetaworldEnvConfig

    gym_kwargs = PrefFlowMetaworldEnvConfig(task=task, image_size=image_size, episode_length=episode_length).gym_kwargs
    return gym.make(GYM_ID, **{**gym_kwargs, **kwargs})
