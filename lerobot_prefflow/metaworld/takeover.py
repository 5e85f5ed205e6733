"""When Meta-World's scripted expert takes the robot from a frozen base: FlowDAgger's disagreement trigger.

No Meta-World import: the gate sees two actions per step, so it is tested (and usable) without the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class DisagreementTakeover:
    """FlowDAgger's ``disagreement`` trigger (microsoft/FlowDAgger ``shared/intervention_handler.py``): the expert
    takes over on the first step the base's action departs from the expert's by ``threshold`` or more (L2 over the
    4-D action, xyz delta and gripper, in [-1, 1]) and holds for the rest of the episode, or, with ``hold_steps``,
    for that many steps, after which the base (reset, so it replans) drives again until the next disagreement.

    Why disagreement and not FlowDAgger's default ``beta_decay`` (a takeover at a random step, with a decaying
    probability): PreferenceFlow learns from (human chunk ≻ robot chunk) pairs at the takeover states. A trigger on
    disagreement puts every takeover where the base is about to do something the expert would not, as a watching
    human does, so each pair's two chunks differ and the preference is informative. A random takeover also lands
    where the base was doing what the expert does, giving pairs whose two chunks are nearly equal but are labelled
    human ≻ robot all the same: label noise for a Bradley-Terry scorer. It is also deterministic given the episode
    (no schedule, no RNG), as the insertion benchmark's gate is.
    """

    threshold: float = 0.5  # FlowDAgger's default `disagreement_threshold`
    hold_steps: int | None = None  # None: hold to the episode's end, as FlowDAgger does
    segments: list[tuple[int, int]] = field(default_factory=list, init=False)  # [start, end) steps, per episode
    trigger_gaps: list[float] = field(default_factory=list, init=False)  # the L2 gap that started each segment

    def __post_init__(self):
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"threshold={self.threshold}: use a positive L2 distance between 4-D actions in [-1, 1]"
                             " (FlowDAgger's default 0.5)")
        if self.hold_steps is not None and self.hold_steps < 1:
            raise ValueError(f"hold_steps={self.hold_steps}: use None (hold to the episode's end) or >= 1")
        self.reset()

    def reset(self) -> None:
        """Start an episode: the base drives."""
        self.step, self.intervening, self._held = 0, False, 0
        self.segments, self.trigger_gaps = [], []

    def expert_holds(self) -> bool:
        """Whether the expert keeps the robot this step whatever the base proposes: the base need not be asked."""
        return self.intervening and (self.hold_steps is None or self._held < self.hold_steps)

    def decide(self, policy_action: np.ndarray | None, expert_action: np.ndarray) -> bool:
        """Whether the expert drives this step; call once per step, before stepping the env.

        ``policy_action`` may be None only while :meth:`expert_holds`.
        """
        human = self.expert_holds()
        if not human:
            if self.intervening:  # the hold is over: hand back, then judge this step's proposal afresh
                self.segments[-1] = (self.segments[-1][0], self.step)
                self.intervening = False
            if policy_action is None:
                raise ValueError("the base's action is needed to judge disagreement on this step")
            gap = float(np.linalg.norm(np.asarray(policy_action, np.float64).reshape(-1)[:4]
                                       - np.asarray(expert_action, np.float64).reshape(-1)[:4]))
            if gap >= self.threshold:
                human, self.intervening, self._held = True, True, 0
                self.segments.append((self.step, self.step))
                self.trigger_gaps.append(gap)
        if human:
            self._held += 1
            self.segments[-1] = (self.segments[-1][0], self.step + 1)
        self.step += 1
        return human
