"""`GuidanceConfig`: how the `prefflow` policy guides its frozen base's flow, nested in `PrefflowConfig` as
`guidance` (`--policy.guidance.<name>`), as LeRobot nests `RTCConfig` in `PI05Config`. Each choice is checked
here, once; the guided update itself is `lerobot_prefflow/guidance.py`, the schedules `guidance_schedule.py`.

The fields used to be flat fields of `PrefflowConfig`; `FLAT_FIELDS` maps those old names to these, for the
migration of an older config.json and for the error an old flag gets (`configuration_prefflow.py`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal, get_args

from .guidance_schedule import GuidanceSchedule, ScheduleKind

# "clean_estimate": ∇F at â0 with v held constant (QGF, the paper). "through_velocity": ∇ of F(â0(x_t)) w.r.t.
# x_t through the frozen velocity field (DPS-style; a velocity pass of its own and its backward per guided step).
GuidanceGradient = Literal["clean_estimate", "through_velocity"]
GRADIENTS: tuple[str, ...] = get_args(GuidanceGradient)


@dataclass
class GuidanceConfig:
    weight: float = 1.0  # λ ≥ 0; 0 reproduces the base exactly
    # How λ is spread over the flow steps (guidance_schedule.py): "constant" (the paper's, every step), "ramp"
    # (λ·(i+1)/T, growing toward the clean end), "last" (only the last `last_steps`), "custom" (`step_weights`,
    # one multiplier per flow step) or "posthoc" (no guidance during the flow; one step a ← a + λ∇F(a) on the
    # finished chunk).
    schedule: ScheduleKind = "constant"
    last_steps: int = 1
    step_weights: list[float] | None = None
    # Follow ∇F/‖∇F‖ instead of ∇F, so that λ is a step length in normalised action units whatever ‖∇F‖ is.
    normalize: bool = False
    gradient: GuidanceGradient = "clean_estimate"
    max_norm: float | None = None  # optional cap on ‖λ∇F‖ per flow step
    # Only these action dims (indices into the base's real action vector) are guided; null: all of them. For
    # example, leave a gripper dim to the base, or probe which dims a scorer's guidance helps.
    dims: list[int] | None = None
    # torch.compile each flow step's guidance (∇F, finite check, cap, update) into one graph: 1.4-1.9x cheaper on
    # CPU, at a one-off compile on the first chunk (20 s on 2 cores; a few s per further batch size). Needs a C++
    # compiler; clean-estimate guidance only.
    compile: bool = False

    def __post_init__(self):
        if self.weight < 0:
            raise ValueError(f"prefflow: `guidance.weight` must be ≥ 0, got {self.weight}.")
        self.schedule_spec()  # the schedule's own checks: its name, n ≥ 1, its weights
        if self.gradient not in GRADIENTS:
            raise ValueError(f"prefflow: `guidance.gradient` must be one of {', '.join(GRADIENTS)}, got "
                             f"{self.gradient!r}.")
        if self.gradient == "through_velocity" and self.compile:
            raise ValueError("prefflow: `guidance.compile` compiles the clean-estimate step only; use it with "
                             "`guidance.gradient=clean_estimate`, or set `guidance.compile=false`.")
        if self.max_norm is not None and self.max_norm <= 0:
            raise ValueError(f"prefflow: `guidance.max_norm` must be > 0 or null, got {self.max_norm}.")
        if self.dims is not None and (not self.dims or len(set(self.dims)) != len(self.dims) or min(self.dims) < 0):
            raise ValueError(f"prefflow: `guidance.dims` must list distinct action dims ≥ 0 (or be null for all), "
                             f"got {self.dims}.")

    def schedule_spec(self) -> GuidanceSchedule:
        """The schedule these fields describe (`GuidanceSchedule` refuses an unknown name, naming the valid ones)."""
        weights = tuple(self.step_weights) if self.step_weights is not None else None
        try:
            return GuidanceSchedule(self.schedule, self.last_steps, weights)
        except ValueError as err:
            raise ValueError(f"prefflow: {err}") from err


# The migration table: each old flat `PrefflowConfig` field → its `GuidanceConfig` field.
FLAT_FIELDS: dict[str, str] = {
    "guidance_weight": "weight",
    "guidance_schedule": "schedule",
    "guidance_last_steps": "last_steps",
    "guidance_step_weights": "step_weights",
    "normalize_guidance": "normalize",
    "guidance_gradient": "gradient",
    "max_guidance_norm": "max_norm",
    "guided_dims": "dims",
    "compile_guidance": "compile",
}


def nest_flat_fields(raw: dict) -> tuple[dict, list[str]]:
    """A prefflow config dict with the old flat fields moved into `raw["guidance"]`, and the names moved. A value
    already in `guidance` wins (e.g. a `--guidance.weight` given over an older config.json's flat one)."""
    moved = [name for name in FLAT_FIELDS if name in raw]
    if not moved:
        return raw, []
    raw = dict(raw)
    nested = {FLAT_FIELDS[name]: raw.pop(name) for name in moved}
    raw["guidance"] = {**nested, **(raw.get("guidance") or {})}
    return raw, moved


def renamed_flags_error(args: Iterable[str], prefix: str = "--policy.") -> str | None:
    """The error for old flat guidance flags among command-line `args`, naming each one's new form (draccus alone
    would call them "unrecognized"); None when there are none."""
    found = []
    for arg in args:
        name = arg[len(prefix):].partition("=")[0] if arg.startswith(prefix) else None
        if name in FLAT_FIELDS:
            found.append(f"`{prefix}{name}` is now `{prefix}guidance.{FLAT_FIELDS[name]}`")
    return f"prefflow: the guidance flags moved into `{prefix}guidance.*`: {'; '.join(found)} (docs/flags.md)." \
        if found else None
