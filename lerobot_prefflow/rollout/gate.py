"""The takeover gate: when the scripted human takes over from the policy, and how it corrects.

Deterministic, on privileged state. Take over when
  (a) ``misaligned``: the tip is within ``near_height`` above the board, within ``near_lateral`` of the port,
      not in the port, moving down or touching, and misaligned beyond the clearance;
  (b) ``jammed``: pressing on something (wrist fz > ``jam_force``) with less than ``jam_progress`` of depth
      progress over ``jam_window`` steps and not seated;
  (c) ``drift``: the tip leaves the safe box (near the workspace edge, or, after ``drift_after`` steps, farther
      than ``drift_lateral`` from the port or higher than ``drift_height``).
The expert starts ``reaction_delay`` steps after the trigger (the policy keeps acting meanwhile), corrects for at
least ``min_segment`` steps, and hands back when the peg is engaged in the port (depth >= ``handback_depth``,
aligned) or after ``max_segment`` steps (:func:`lerobot_prefflow.rollout.episodes.run_takeover_episode`; the
scripted teleoperator, :mod:`lerobot_prefflow.sim.lerobot_robot.human`, applies the same rules under LeRobot).

Light: numpy and the sim's task tables, scene limits and expert (no MuJoCo), since the teleoperator's config
(imported by LeRobot's plugin discovery) holds a :class:`GateConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_prefflow.sim.expert import ExpertParams
from lerobot_prefflow.sim.scene import WORKSPACE_HI, WORKSPACE_LO
from lerobot_prefflow.sim.tasks import TaskSpec


@dataclass
class GateConfig:
    near_height: float = 0.004
    near_lateral: float = 0.02
    jam_force: float = 3.0
    jam_window: int = 12
    jam_progress: float = 0.0005
    edge_margin: float = 0.005
    drift_after: int = 90
    drift_lateral: float = 0.03
    drift_height: float = 0.07
    reaction_delay: int = 6
    min_segment: int = 15
    max_segment: int = 150
    handback_depth: float = 0.003
    cooldown: int = 5
    max_takeovers: int = 6


# A correcting human is more careful than a demonstrating one: slower moves, same precision. And local: they
# nudge the peg over the port a few millimetres up rather than pulling back to the demo's 15 mm hover, so the
# correction differs from the robot's chunk where the robot was wrong (where, not whether, to go down).
CORRECTION_EXPERT_PARAMS = ExpertParams(v_free=0.05, v_descend=0.02, v_insert=0.015, w_yaw=0.6, dwell_steps=10,
                                        hover=0.004, lift=0.003)


class TakeoverGate:
    def __init__(self, spec: TaskSpec, cfg: GateConfig | None = None):
        self.spec = spec
        self.cfg = cfg or GateConfig()
        self.reset()

    def reset(self) -> None:
        self._depths: list[float] = []

    def observe(self, state: dict) -> None:
        self._depths.append(float(state["insertion_depth"]))

    def check(self, state: dict, step: int) -> str | None:
        """The takeover reason for this state, or None. Call :meth:`observe` every step first."""
        c, spec = self.cfg, self.spec
        depth = state["insertion_depth"]
        height = -depth
        seated = depth >= spec.depth - spec.seat_tolerance
        if state["is_success"] or seated:
            return None
        in_port = depth > 0.0005 and state["misalignment"] <= spec.clearance + 3e-4
        vz = float(state["tip_vel"][2])
        touching = float(state["wrist_force"][2]) > c.jam_force
        if (not in_port and height < c.near_height and state["lateral_err"] < c.near_lateral
                and state["misalignment"] > spec.clearance and (vz < 0.0 or touching)):
            return "misaligned"
        h = self._depths
        if touching and len(h) > c.jam_window and h[-1] - h[-1 - c.jam_window] < c.jam_progress:
            return "jammed"
        tip = state["tip_pos"]
        lo, hi = WORKSPACE_LO[:3] + c.edge_margin, WORKSPACE_HI[:3] - c.edge_margin
        if np.any(tip[:2] < lo[:2]) or np.any(tip[:2] > hi[:2]) or tip[2] > hi[2]:
            return "drift"
        if step >= c.drift_after and (state["lateral_err"] > c.drift_lateral or height > c.drift_height):
            return "drift"
        return None
