"""``PrefflowScriptedTeleop``: the scripted human as a LeRobot ``Teleoperator`` (``--teleop.type=prefflow_scripted``).

Contract:

- It acts on the simulated robot with the same ``sim_id`` in this process
  (:mod:`lerobot_prefflow.sim.lerobot_robot.session` explains the registry); it may connect before the robot
  (``lerobot-record`` does), but ``get_action`` needs the robot connected.
- ``action_features`` are the robot's (``x.pos y.pos z.pos yaw.pos``, absolute tip target in the detector frame),
  so LeRobot records its actions under the robot's action names.
- It is *non-actuated*: ``feedback_features`` is empty and it has no ``enable_torque``/``disable_torque``, like a
  device that re-references at the robot's pose when it engages (the expert's ``takeover`` restarts from the
  current state). ``--strategy.smooth_handover=false`` therefore fits it; with LeRobot's default (true) DAgger
  asks it once for a slide target and slides the follower there, unrecorded, over about 1 s
  (``lerobot/common/control_utils.py`` ``follower_smooth_move_to``).
- ``get_action`` answers with the :class:`~lerobot_prefflow.sim.lerobot_robot.human.ScriptedHuman`'s expert from
  the privileged state of the current tick; the human's decisions (gate, handback, demo boundaries) run on every
  control step whether or not LeRobot asks it anything.
"""

from __future__ import annotations

import logging

from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_prefflow.sim.lerobot_robot.config_teleop import PrefflowScriptedTeleopConfig
from lerobot_prefflow.sim.lerobot_robot.human import ScriptedHuman
from lerobot_prefflow.sim.lerobot_robot.robot import ACTION_KEYS
from lerobot_prefflow.sim.lerobot_robot.session import SimSession, get_session, release_session

logger = logging.getLogger(__name__)


class PrefflowScriptedTeleop(Teleoperator):
    config_class = PrefflowScriptedTeleopConfig
    name = "prefflow_scripted"

    def __init__(self, config: PrefflowScriptedTeleopConfig):
        super().__init__(config)
        self.config = config
        self.session: SimSession | None = None
        self.human: ScriptedHuman | None = None

    @property
    def action_features(self) -> dict:
        return {key: float for key in ACTION_KEYS}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self.human is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        cfg = self.config
        self.session = get_session(cfg.sim_id)
        self.human = ScriptedHuman(cfg.mode, gate=cfg.gate, link_dir=cfg.link_dir,
                                   look_again_after=cfg.look_again_after, look_again_steps=cfg.look_again_steps)
        self.session.add_observer(self.human)
        logger.info("%s connected: mode %s, sim_id %s, link %s", self, cfg.mode, cfg.sim_id, cfg.link_dir)

    def get_action(self) -> dict:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected; call connect() first")
        self.session.require_env(f"{self}")
        action = self.human.act(self.session)
        return {k: float(action[i]) for i, k in enumerate(ACTION_KEYS)}

    def send_feedback(self, feedback: dict) -> None:
        # Non-actuated: nothing to drive (LeRobot only calls this for teleops with feedback_features).
        pass

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self.session.remove_observer(self.human)
        self.human.close()
        release_session(self.config.sim_id)
        self.human, self.session = None, None
