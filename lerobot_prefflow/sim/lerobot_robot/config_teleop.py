"""LeRobot ``TeleoperatorConfig`` of the scripted human: ``--teleop.type=prefflow_scripted``.

Cheap to import (imported by ``lerobot_prefflow/__init__.py`` in every ``lerobot-*`` command): LeRobot's config
base and the takeover gate's dataclass (numpy only), never MuJoCo.

``make_device_from_device_class`` strips ``Config`` (``PrefflowScriptedTeleopConfig`` → ``PrefflowScriptedTeleop``)
and, this module being ``config_teleop``, finds the device in ``lerobot_prefflow.sim.lerobot_robot.teleop``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.teleoperators.config import TeleoperatorConfig

from lerobot_prefflow.rollout.gate import GateConfig
from lerobot_prefflow.sim.lerobot_robot.config_robot import DEFAULT_SIM_ID
from lerobot_prefflow.sim.lerobot_robot.human import MODES

TELEOP_TYPE = "prefflow_scripted"


@TeleoperatorConfig.register_subclass(TELEOP_TYPE)
@dataclass(kw_only=True)
class PrefflowScriptedTeleopConfig(TeleoperatorConfig):
    """The scripted human's hand on the simulated cell (see ``lerobot_prefflow/sim/lerobot_robot/human.py``).

    Args:
        sim_id: the simulated robot to act on; must equal ``--robot.sim_id`` (same process).
        mode: ``demo`` for ``lerobot-record`` (demonstrates every episode), ``takeover`` for
            ``lerobot-rollout --strategy.type=dagger`` (corrects when the takeover gate fires).
        link_dir: folder of the link to the keyboard driver
            (``python -m lerobot_prefflow.sim.lerobot_robot.keyboard_driver``), which types LeRobot's keys for this
            human. Without it the human cannot press keys: demos follow LeRobot's timers, and takeovers never happen
            unless somebody presses the keys.
        gate: the takeover gate's thresholds, as ``prefflow-sim takeovers`` uses them
            (e.g. ``--teleop.gate.reaction_delay=6 --teleop.gate.max_takeovers=2``).
        look_again_after: takeover mode: after this many actions of a correction, pause once (DAgger PAUSED) and
            then continue it; 0 = never. Produces the joined corrections DAgger's continuous recording cannot mark.
        look_again_steps: control steps such a pause lasts.
    """

    sim_id: str = DEFAULT_SIM_ID
    mode: str = "demo"
    link_dir: str | None = None
    gate: GateConfig = field(default_factory=GateConfig)
    look_again_after: int = 0
    look_again_steps: int = 10

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"--teleop.mode={self.mode!r}; use demo (lerobot-record) or takeover "
                             "(lerobot-rollout --strategy.type=dagger)")
        if self.look_again_after < 0 or self.look_again_steps < 1:
            raise ValueError("--teleop.look_again_after must be >= 0 and --teleop.look_again_steps >= 1")
