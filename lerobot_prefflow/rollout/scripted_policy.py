"""A scripted stand-in for a frozen base policy, for tests and pipeline smoke runs (not a learned policy)."""

from __future__ import annotations

import numpy as np

from lerobot_prefflow.sim.expert import ExpertParams, ScriptedExpert


class BiasedScriptedPolicy:
    """A stand-in "frozen base policy" with the failure mode the benchmark is built around.

    It is the scripted expert with a *systematic* localisation bias (``bias`` x clearance, in a per-episode random
    direction, plus a yaw bias) and no jam recovery: it aligns to the wrong spot and pushes down. It reads
    privileged state through ``env``, so it is for tests and pipeline smoke runs, not a learned policy.
    """

    def __init__(self, env, bias: float = 2.0, yaw_bias: float = 0.5, seed: int = 0):
        self.env = env.unwrapped
        self.spec = self.env.spec_task
        self.bias, self.yaw_bias = bias, yaw_bias
        self.rng = np.random.default_rng(seed)
        self.expert: ScriptedExpert | None = None

    def reset(self) -> None:
        spec = self.spec
        params = ExpertParams(perception_xy=0.0, perception_yaw=0.0, max_recoveries=0)
        self.expert = ScriptedExpert(spec, seed=int(self.rng.integers(2**31)), params=params)
        state = self.env.privileged_state()
        self.expert.reset(state)
        ang = self.rng.uniform(0, 2 * np.pi)
        b = self.bias * spec.clearance * np.array([np.cos(ang), np.sin(ang)])
        yb = self.yaw_bias * spec.yaw_limit * self.rng.choice([-1.0, 1.0])
        self.expert.estimate = self.expert.estimate + np.array([b[0], b[1], yb])
        self.expert.phase = "approach" if state["insertion_depth"] < 0 else self.expert.phase

    def act(self, obs: dict, task: str) -> np.ndarray:
        return self.expert.act(self.env.privileged_state())

