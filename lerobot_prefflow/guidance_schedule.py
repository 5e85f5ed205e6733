"""Guidance schedules: how much of λ each of the sampler's T flow steps gets, as data.

Flow step i = 0 … T − 1 moves the sample from flow time t_i = 1 − i/T to t_{i+1} (pi05's convention: t = 1 is
noise, t = 0 the action; dt = −1/T). A schedule gives the multiplier w_i of λ at each step:

| kind       | w_i                                | what it is                                                        |
|------------|------------------------------------|-------------------------------------------------------------------|
| `constant` | 1                                  | the paper's (QGF's) update at every step                          |
| `ramp`     | (i + 1) / T                        | grows toward the clean end; the last step gets the full λ         |
| `last`     | 1 on the last n steps, else 0      | guidance only near the end, where the base no longer re-predicts  |
| `custom`   | the given T weights                | anything else (e.g. one step alone, to measure what survives)     |
| `posthoc`  | 0, then a ← a + λ·∇F(a) once       | one gradient step on the finished chunk, after the flow           |

At T = 1, `constant`, `ramp`, `last` and `posthoc` are the same update: â0 + λ·∇F(â0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

# The schedule names, listed once: `GuidanceConfig.schedule` is typed by this Literal (so draccus refuses another
# name on the command line) and `GuidanceSchedule` checks Python callers against it.
ScheduleKind = Literal["constant", "ramp", "last", "custom", "posthoc"]
SCHEDULES: tuple[str, ...] = get_args(ScheduleKind)


@dataclass(frozen=True)
class GuidanceSchedule:
    kind: ScheduleKind = "constant"
    last_steps: int = 1  # n, for `last`
    step_weights: tuple[float, ...] | None = None  # one per flow step, for `custom`

    def __post_init__(self):
        if self.kind not in SCHEDULES:
            raise ValueError(f"Unknown guidance schedule {self.kind!r}; choose one of {', '.join(SCHEDULES)}.")
        if self.last_steps < 1:
            raise ValueError(f"The `last` schedule guides the last n ≥ 1 flow steps, got n = {self.last_steps}.")
        if self.kind == "custom":
            if not self.step_weights:
                raise ValueError("The `custom` schedule needs one weight per flow step (`guidance.step_weights`).")
            if min(self.step_weights) < 0:
                raise ValueError(f"Guidance step weights must be ≥ 0, got {list(self.step_weights)}.")

    @property
    def posthoc(self) -> bool:
        return self.kind == "posthoc"

    def check(self, num_steps: int) -> None:
        """Refuse a schedule that does not fit a sampler of `num_steps` flow steps."""
        if self.kind == "last" and self.last_steps > num_steps:
            raise ValueError(f"The `last` schedule guides the last {self.last_steps} flow steps, but the sampler takes "
                             f"{num_steps}. Lower `guidance.last_steps` to ≤ {num_steps} or raise "
                             "`num_inference_steps`.")
        if self.kind == "custom" and len(self.step_weights) != num_steps:
            raise ValueError(f"`guidance.step_weights` has {len(self.step_weights)} weights but the sampler takes "
                             f"{num_steps} flow steps; give one weight per step.")

    def weights(self, num_steps: int) -> list[float]:
        """w_0 … w_{T−1}: the multiplier of λ at each flow step (all 0 for `posthoc`)."""
        self.check(num_steps)
        steps = range(num_steps)
        if self.kind == "constant":
            return [1.0 for _ in steps]
        if self.kind == "ramp":
            return [(i + 1) / num_steps for i in steps]
        if self.kind == "last":
            return [1.0 if i >= num_steps - self.last_steps else 0.0 for i in steps]
        if self.kind == "custom":
            return [float(w) for w in self.step_weights]
        return [0.0 for _ in steps]
