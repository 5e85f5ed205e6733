"""LeRobot ``RobotConfig`` of the simulated insertion cell: ``--robot.type=prefflow_sim``.

Cheap to import (LeRobot's plugin discovery imports it in every ``lerobot-*`` command through
``lerobot_prefflow/__init__.py``): LeRobot's config base, the task tables and the seed ranges, never MuJoCo.

The device class is found by LeRobot's ``make_device_from_device_class`` (``lerobot/utils/import_utils.py``): it
strips ``Config`` from the class name (``PrefflowSimRobotConfig`` → ``PrefflowSimRobot``) and, because this module
is named ``config_robot``, also looks in ``lerobot_prefflow.sim.lerobot_robot.robot``, where the robot lives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.robots.config import RobotConfig

from lerobot_prefflow.sim.seeds import SEED_BASES, SEED_RANGE_SIZE
from lerobot_prefflow.sim.tasks import SPLITS, TASKS

ROBOT_TYPE = "prefflow_sim"
SIM_CAMERAS = ("wrist", "front", "side")
DEFAULT_SIM_ID = "sim0"


@RobotConfig.register_subclass(ROBOT_TYPE)
@dataclass(kw_only=True)
class PrefflowSimRobotConfig(RobotConfig):
    """The MuJoCo insertion env as a LeRobot robot (``lerobot_prefflow/sim/lerobot_robot/robot.py`` has its contract).

    Args:
        sim_id: key of the shared simulation; give the scripted teleoperator the same ``--teleop.sim_id``.
        task: connector, one of ethernet | usb | sata | charger.
        split: ``demo`` (calibrated port detector: demonstrations) or ``deploy`` (bumped detector: takeovers).
        image_size: side of the square camera images, pixels.
        camera_names: which of wrist | front | side to expose (not ``cameras``: LeRobot reads a robot config's
            ``cameras`` as a dict of camera configs).
        seeds: seed range of the episodes (demos | takeovers | validation | evaluation, see ``sim/seeds.py``);
            episode i of a session uses seed ``range start + seed_offset + i``.
        seed_offset: first seed within the range.
        episode_length: control steps after which an unfinished episode ends (the env's time limit).
        hold_steps: control steps a finished episode is held (the seated peg stays in view) before the robot resets
            itself; the scripted human can hold it longer (never during a correction or a recorded demo).
        results_file: append one JSON line per finished episode here (``episode``, ``seed``, ``success``,
            ``steps``, ...): how success is measured under ``lerobot-rollout``, which records no outcome itself.
        results_append: append to an existing, non-empty ``results_file`` (another run's lines stay in it); by
            default the robot refuses such a file, so that one file never mixes two runs.
        stop_after_episodes: once this many episodes have finished, stop the LeRobot command as an operator's
            Ctrl-C would (SIGINT to this process: LeRobot's signal handler ends the loop and tears down cleanly);
            0 = never.
        seed_policy_noise: at the first observation of every episode, seed torch's global generator with the
            episode's seed, so the policy's flow noise is a function of the episode: two deployments on the same
            seeds then differ only by the policy (paired). Exact under synchronous inference; RTC's inference
            thread draws its noise at times of its own.
    """

    sim_id: str = DEFAULT_SIM_ID
    task: str = "usb"
    split: str = "demo"
    image_size: int = 64
    camera_names: list[str] = field(default_factory=lambda: list(SIM_CAMERAS))
    seeds: str = "demos"
    seed_offset: int = 0
    episode_length: int = 300
    hold_steps: int = 10
    results_file: str | None = None
    results_append: bool = False
    stop_after_episodes: int = 0
    seed_policy_noise: bool = True

    def __post_init__(self):
        # RobotConfig.__post_init__ only checks a `cameras` dict of camera configs, which this config has not.
        super().__post_init__()
        if self.task not in TASKS:
            raise ValueError(f"--robot.task={self.task!r} is not an insertion task; use one of {', '.join(TASKS)}")
        if self.split not in SPLITS:
            raise ValueError(f"--robot.split={self.split!r} is unknown; use one of {', '.join(SPLITS)}")
        if self.seeds not in SEED_BASES:
            raise ValueError(f"--robot.seeds={self.seeds!r} is not a seed range; use one of {', '.join(SEED_BASES)}")
        if not 0 <= self.seed_offset < SEED_RANGE_SIZE:
            raise ValueError(f"--robot.seed_offset={self.seed_offset} is outside the range's {SEED_RANGE_SIZE} seeds")
        unknown = [c for c in self.camera_names if c not in SIM_CAMERAS]
        if unknown or not self.camera_names or len(set(self.camera_names)) != len(self.camera_names):
            raise ValueError(f"--robot.camera_names={self.camera_names} must be distinct names from "
                             f"{list(SIM_CAMERAS)}, e.g. --robot.camera_names='[wrist,front]'")
        if self.image_size < 16:
            raise ValueError(f"--robot.image_size={self.image_size} is too small; use >= 16 (default 64)")
        if self.episode_length < 1 or self.hold_steps < 0:
            raise ValueError("--robot.episode_length must be >= 1 and --robot.hold_steps >= 0")
        if self.stop_after_episodes < 0:
            raise ValueError(f"--robot.stop_after_episodes={self.stop_after_episodes}; use 0 (never) or a count")
