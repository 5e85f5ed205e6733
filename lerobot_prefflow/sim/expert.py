"""The scripted expert that plays "the human": demos, and corrections during takeovers.

It reads privileged state (the true port pose seen through perception noise, and the EE state) and drives the
peg through four phases, approach -> align (yaw and fine xy at hover height) -> descend -> insert, with a
lift-and-realign recovery when the peg jams on the board or arrives misaligned. It keeps its own commanded target
and moves it toward the phase's goal at a bounded, per-segment random speed, so it can take over from any state:
:meth:`ScriptedExpert.takeover` restarts the command from the current EE pose and picks the phase from the state.

Human-like imperfection, all from its own seeded generator (never the env's):
- perception noise on the port pose, 0.2 x clearance (xy, per axis) and 0.2 x the yaw limit, re-drawn after each
  recovery (a human looks again), always below the clearance, so most attempts insert first time;
- action noise (0.25 mm in free space, 0.03 mm near the port);
- non-constant speed: a per-segment speed scale in [0.7, 1.3] plus a slow Ornstein-Uhlenbeck modulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_prefflow.sim.tasks import TaskSpec, misalignment, world_to_frame, wrap_angle

HOVER = 0.015  # tip height above the board for the align phase
PRE_INSERT = 0.002  # height at which descend hands over to insert
LIFT = 0.008  # height to lift to when recovering


@dataclass
class ExpertParams:
    v_free: float = 0.10  # m/s in free space
    v_descend: float = 0.04
    v_insert: float = 0.025
    w_yaw: float = 1.2  # rad/s
    perception_xy: float = 0.2  # x clearance, per axis std
    perception_yaw: float = 0.2  # x yaw limit, std
    action_noise_free: float = 0.00025
    action_noise_fine: float = 0.00003
    speed_scale_range: tuple[float, float] = (0.7, 1.3)
    jam_window: int = 8  # control steps without depth progress while pushing = jammed
    max_recoveries: int = 20
    dwell_steps: int = 0  # steps to hold still once aligned at hover before descending (a correcting human re-checks)
    hover: float = HOVER  # height of the approach / align phases
    lift: float = LIFT  # height to lift to when the peg sits misaligned on the board


class ScriptedExpert:
    """``act(state) -> [x, y, z, yaw]`` from ``env.unwrapped.privileged_state()``; call ``reset``/``takeover`` first.

    It plans in the world from what it sees (the true port pose through its own perception noise, not the cell's
    detector) and returns the action in the detector frame the env's controller expects, so a human's corrections
    undo the detector's error.
    """

    def __init__(self, spec: TaskSpec, seed: int | None = None, params: ExpertParams | None = None, fps: int = 30):
        self.spec = spec
        self.p = params or ExpertParams()
        self.dt = 1.0 / fps
        self.rng = np.random.default_rng(seed)
        self.phase = "approach"
        self.cmd = np.zeros(4)
        self.estimate = np.zeros(3)
        self.recoveries = 0
        self._depth_hist: list[float] = []
        self._speed = 1.0
        self._ou = 0.0
        self._dwell = 0

    # -------------------------------------------------------------- control
    def reset(self, state: dict, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.recoveries = 0
        self.takeover(state)

    def takeover(self, state: dict) -> None:
        """Start (or restart) control from the current state; the phase is chosen from the state."""
        self.cmd = np.concatenate([state["tip_pos"], [state["tip_yaw"]]]).astype(float)
        self._look(state)
        self._depth_hist = []
        self._new_segment()
        self.phase = self._infer_phase(state)

    def _look(self, state: dict) -> None:
        px, py, pyaw = state["port_pose"]
        sxy = self.p.perception_xy * self.spec.clearance
        syaw = self.p.perception_yaw * self.spec.yaw_limit
        n = self.rng.normal(size=3)
        self.estimate = np.array([px + sxy * n[0], py + sxy * n[1], pyaw + syaw * n[2]])

    def _new_segment(self) -> None:
        self._speed = self.rng.uniform(*self.p.speed_scale_range)

    def _est_errors(self, state: dict) -> tuple[float, float, float, float]:
        """(ex, ey, yaw_err, misalignment) of the tip with respect to the *estimated* port pose."""
        ex, ey, _, yaw = world_to_frame(np.r_[state["tip_pos"], state["tip_yaw"]], self.estimate)
        yaw_err = wrap_angle(yaw, self.spec.symmetry)
        return ex, ey, yaw_err, misalignment(self.spec, ex, ey, yaw_err)

    def _infer_phase(self, state: dict) -> str:
        height = -state["insertion_depth"]
        in_port = state["insertion_depth"] > 0.0005 and state["misalignment"] <= self.spec.clearance + 3e-4
        if in_port:
            return "insert"
        _, _, _, mis = self._est_errors(state)
        if height < 0.003 and mis > 0.5 * self.spec.clearance:
            return "lift"
        return "approach"

    def _goal_yaw(self, state: dict) -> float:
        """Estimated port yaw, unwrapped next to the current yaw (symmetric connectors take the nearest turn)."""
        eyaw = self.estimate[2]
        return state["tip_yaw"] - wrap_angle(state["tip_yaw"] - eyaw, self.spec.symmetry)

    def _move(self, goal: np.ndarray, v: float, w: float) -> None:
        """Move the command toward ``goal`` at speed <= v (m/s) and yaw rate <= w, slowing near the goal."""
        self._ou += -0.15 * self._ou + 0.08 * self.rng.normal()
        scale = self._speed * float(np.clip(1.0 + self._ou, 0.5, 1.5))
        d = goal[:3] - self.cmd[:3]
        dist = float(np.linalg.norm(d))
        step = min(v * scale * self.dt, dist, 0.15 * dist + 0.0004)  # decelerate over the last few mm
        if dist > 1e-9:
            self.cmd[:3] += d / dist * step
        dyaw = goal[3] - self.cmd[3]
        self.cmd[3] += float(np.clip(dyaw, -w * scale * self.dt, w * scale * self.dt))

    def act(self, state: dict) -> np.ndarray:
        spec, p = self.spec, self.p
        height = -state["insertion_depth"]
        ex_, ey_, _ = self.estimate
        yaw_goal = self._goal_yaw(state)
        _, _, yaw_e, mis = self._est_errors(state)
        fine = False

        if self.phase == "lift":
            goal = np.array([state["tip_pos"][0], state["tip_pos"][1], p.lift + 0.001, self.cmd[3]])
            self._move(goal, p.v_descend * 1.5, p.w_yaw)
            if height >= p.lift:
                self.phase = "approach"
                self._new_segment()
        if self.phase == "approach":
            goal = np.array([ex_, ey_, p.hover, yaw_goal])
            self._move(goal, p.v_free, p.w_yaw)
            if np.linalg.norm(goal[:3] - self.cmd[:3]) < 0.001 and abs(goal[3] - self.cmd[3]) < 0.01:
                self.phase = "align"
                self._new_segment()
        if self.phase == "align":
            fine = True
            goal = np.array([ex_, ey_, min(p.hover, max(height, PRE_INSERT + 0.003)), yaw_goal])
            self._move(goal, p.v_descend, p.w_yaw)
            speed = float(np.linalg.norm(state["tip_vel"]))
            if mis < 0.3 * spec.clearance and speed < 0.01:
                self._dwell += 1
                if self._dwell > p.dwell_steps:
                    self.phase = "descend"
                    self._dwell = 0
                    self._new_segment()
        if self.phase == "descend":
            fine = True
            goal = np.array([ex_, ey_, PRE_INSERT - 0.0005, yaw_goal])
            self._move(goal, p.v_descend, p.w_yaw)
            if height <= PRE_INSERT:
                self.phase = "insert"
                self._depth_hist = []
                self._new_segment()
        if self.phase == "insert":
            fine = True
            goal = np.array([ex_, ey_, -spec.depth - 0.003, yaw_goal])
            self._move(goal, p.v_insert, p.w_yaw)
            self._depth_hist.append(state["insertion_depth"])
            if self._jammed(state):
                self.recoveries += 1
                self._look(state)  # look again
                self.cmd[:3] = state["tip_pos"]  # release the push
                self.phase = "lift"
                self._depth_hist = []

        sigma = p.action_noise_fine if fine else p.action_noise_free
        noise = np.concatenate([self.rng.normal(scale=sigma, size=3), [self.rng.normal(scale=sigma * 5)]])
        return world_to_frame(self.cmd + noise, state["port_estimate"]).astype(np.float32)

    def _jammed(self, state: dict) -> bool:
        """Pushing down (command well below the tip) with no depth progress over the last few steps."""
        if state["is_success"] or self.recoveries >= self.p.max_recoveries:
            return False
        h = self._depth_hist
        n = self.p.jam_window
        if len(h) < n:
            return False
        no_progress = h[-1] - h[-n] < 0.0003
        pushing = (state["tip_pos"][2] - self.cmd[2]) > 0.003
        return bool(no_progress and pushing)


def expert_seed(episode_seed: int) -> int:
    from lerobot_prefflow.sim.seeds import EXPERT_SEED_SALT

    return int(episode_seed) * 1_000_003 + EXPERT_SEED_SALT


def run_expert_episode(env, seed: int, max_steps: int | None = None, expert: ScriptedExpert | None = None,
                       on_step=None) -> dict:
    """Roll the expert out in ``env`` (a gym env, wrapped or not) from ``reset(seed)``.

    ``on_step(obs, action, info)`` is called with the observation *before* each action. Returns a summary dict.
    """
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    expert = expert or ScriptedExpert(base.spec_task, fps=base.metadata["render_fps"])
    expert.reset(base.privileged_state(), seed=expert_seed(seed))
    limit = max_steps or getattr(env, "_max_episode_steps", None) or 300
    steps, terminated, truncated = 0, False, False
    while steps < limit and not (terminated or truncated):
        action = expert.act(base.privileged_state())
        if on_step is not None:
            on_step(obs, action, info)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
    return {
        "seed": seed,
        "success": bool(info["is_success"]),
        "steps": steps,
        "recoveries": expert.recoveries,
        "final_info": info,
    }
