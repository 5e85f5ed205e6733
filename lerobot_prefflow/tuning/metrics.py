"""Grid candidates, the per-window metrics (pure functions) and the selection rule of `prefflow-tune`."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..guidance_schedule import SCHEDULES, GuidanceSchedule

MIN_GAP = 1e-6  # windows whose ‖h − r‖ (normalised) is below this have no correction to close; left out


class TuningError(ValueError):
    """Bad input to `prefflow-tune`: the message names the fix."""


# ------------------------------------------------------------------------------------------------ candidates
@dataclass(frozen=True)
class Candidate:
    weight: float  # λ
    schedule: GuidanceSchedule = field(default_factory=GuidanceSchedule)

    @property
    def schedule_name(self) -> str:
        return f"last:{self.schedule.last_steps}" if self.schedule.kind == "last" else self.schedule.kind

    @property
    def label(self) -> str:
        return "λ=0 (base)" if self.weight == 0 else f"λ={self.weight:g} {self.schedule_name}"

    def config_fields(self) -> dict:
        """The `GuidanceConfig` fields (`PrefflowConfig.guidance`) that select this candidate."""
        fields = {"weight": float(self.weight), "schedule": self.schedule.kind}
        if self.schedule.kind == "last":
            fields["last_steps"] = self.schedule.last_steps
        if self.schedule.kind == "custom":
            fields["step_weights"] = list(self.schedule.step_weights)
        return fields


def parse_lambdas(text: str | Sequence[float] | None) -> list[float]:
    """"0.5,1,2" → [0.5, 1.0, 2.0]: positive, distinct, in order (λ = 0 is always evaluated as the base)."""
    values = text if not isinstance(text, str) else [v for v in text.replace(" ", "").split(",") if v]
    out: list[float] = []
    for v in values or []:
        try:
            x = float(v)
        except ValueError as err:
            raise TuningError(f"`--lambdas`: {v!r} is not a number; give a list such as --lambdas=0.5,1,2,4") from err
        if not math.isfinite(x) or x < 0:
            raise TuningError(f"`--lambdas`: λ must be ≥ 0 and finite, got {v}.")
        if x > 0 and x not in out:
            out.append(x)
    return out


def parse_schedules(text: str | Sequence[str] | None, config) -> list[GuidanceSchedule]:
    """Schedule names (guidance_schedule.py): constant, ramp, last (the config's `guidance.last_steps`), last:N,
    custom (the config's `guidance.step_weights`), posthoc. None or empty: the config's own schedule.
    `config`: a `PrefflowConfig` (only its `guidance` is read)."""
    names = text if not isinstance(text, str) else [v for v in text.replace(" ", "").split(",") if v]
    guidance = config.guidance
    if not names:
        return [guidance.schedule_spec()]
    out: list[GuidanceSchedule] = []
    for name in names:
        kind, _, arg = name.partition(":")
        if kind not in SCHEDULES:
            raise TuningError(f"`--schedules`: unknown schedule {name!r}; choose from {', '.join(SCHEDULES)} "
                              "(`last:N` guides the last N flow steps).")
        try:
            if kind == "last":
                spec = GuidanceSchedule("last", int(arg) if arg else guidance.last_steps)
            elif kind == "custom":
                if not guidance.step_weights:
                    raise TuningError("`--schedules=custom` uses the checkpoint's `guidance.step_weights`, and it has "
                                      "none; set them in its config.json or tune another schedule.")
                spec = GuidanceSchedule("custom", step_weights=tuple(guidance.step_weights))
            else:
                spec = GuidanceSchedule(kind)
        except ValueError as err:
            if isinstance(err, TuningError):
                raise
            raise TuningError(f"`--schedules`: {name!r}: {err}") from err
        if spec not in out:
            out.append(spec)
    return out


def make_grid(lambdas: Sequence[float], schedules: Sequence[GuidanceSchedule]) -> list[Candidate]:
    """The base (λ = 0) first, then every (λ, schedule), schedules in the given order within each λ."""
    if not lambdas or not schedules:
        raise TuningError("The grid is empty: give at least one λ > 0 and one schedule, e.g. "
                          "`--lambdas=0.5,1,2,4,8 --schedules=constant` (λ = 0, the base, is always evaluated).")
    return [Candidate(0.0, schedules[0])] + [Candidate(w, s) for w in lambdas for s in schedules]


# ------------------------------------------------------------------------------------------------ pure metrics
def gap_metrics(robot: Tensor, human: Tensor, guided: Tensor, min_gap: float = MIN_GAP) -> dict[str, Tensor]:
    """Per-window metrics of guided chunks g against robot r and human h chunks, each (N, K, A) (any units).

    Returns (N,) tensors: gap_closed = <g − r, h − r>/‖h − r‖², overshoot = max(0, gap_closed − 1),
    drift = ‖(g − r) − gap_closed·(h − r)‖/‖h − r‖, gap = ‖h − r‖, move = ‖g − r‖, and `valid` (‖h − r‖ > min_gap;
    the ratios are 0 where it is not).
    """
    d = (human - robot).flatten(1).double()
    m = (guided - robot).flatten(1).double()
    gap2 = (d * d).sum(1)
    gap = gap2.sqrt()
    valid = gap > min_gap
    safe2 = torch.where(valid, gap2, torch.ones_like(gap2))
    closed = torch.where(valid, (m * d).sum(1) / safe2, torch.zeros_like(gap2))
    drift = torch.where(valid, (m - closed[:, None] * d).norm(dim=1) / safe2.sqrt(), torch.zeros_like(gap2))
    return {"gap_closed": closed, "overshoot": (closed - 1).clamp_min(0), "drift": drift, "gap": gap,
            "move": m.norm(dim=1), "valid": valid}


def anchor_move(robot: Tensor, guided: Tensor) -> Tensor:
    """‖g − r‖ per anchor over its (K, A) window, in the units of the inputs; (N,)."""
    return (guided - robot).flatten(1).double().norm(dim=1)


def _quantile(values: np.ndarray, q: float) -> float | None:
    return float(np.quantile(values, q)) if values.size else None


def _mean(values: np.ndarray) -> float | None:
    return float(values.mean()) if values.size else None


@dataclass
class CandidateAccumulator:
    """Per-window and per-anchor values of one candidate over the whole held-out set, and its safety view."""

    gap_closed: list[np.ndarray] = field(default_factory=list)
    overshoot: list[np.ndarray] = field(default_factory=list)
    drift: list[np.ndarray] = field(default_factory=list)
    anchor_moves: list[np.ndarray] = field(default_factory=list)
    abs_moves: list[np.ndarray] = field(default_factory=list)  # (N, K, A) |g − r| action units, scored window
    clipped_steps: int = 0
    guided_steps: int = 0
    non_finite_steps: int = 0
    largest: dict | None = None

    def add_windows(self, metrics: dict[str, Tensor]) -> None:
        keep = metrics["valid"]
        for key in ("gap_closed", "overshoot", "drift"):
            getattr(self, key).append(metrics[key][keep].cpu().numpy())

    def add_anchors(self, moves: Tensor) -> None:
        self.anchor_moves.append(moves.cpu().numpy())

    def add_safety(self, window_abs: Tensor, chunk_abs: Tensor, rows: Sequence[dict], clipped: int, guided: int,
                   non_finite: int = 0) -> None:
        """|g − r| in action units: on the scored window (N, K, A) for the distribution, on the whole chunk
        (N, H, A) for the largest move; `rows` name each state (episode, frame, role)."""
        self.abs_moves.append(window_abs.cpu().numpy())
        self.clipped_steps += int(clipped)
        self.guided_steps += int(guided)
        self.non_finite_steps += int(non_finite)
        if chunk_abs.numel():
            flat = int(chunk_abs.argmax())
            n, step, dim = np.unravel_index(flat, tuple(chunk_abs.shape))
            value = float(chunk_abs.flatten()[flat])
            if self.largest is None or value > self.largest["value"]:
                self.largest = {"value": value, "dim": int(dim), "chunk_step": int(step), **rows[int(n)]}

    def summary(self, action_names: Sequence[str] | None = None, capped: bool = True) -> dict:
        cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)  # noqa: E731
        closed, over, drift, anchors = (cat(p) for p in (self.gap_closed, self.overshoot, self.drift,
                                                        self.anchor_moves))
        out = {
            "n_windows": int(closed.size), "gap_closed_mean": _mean(closed), "gap_closed_median": _quantile(closed, 0.5),
            "overshoot_mean": _mean(over), "overshoot_share": _mean((closed > 1).astype(float)),
            "drift_mean": _mean(drift), "n_anchors": int(anchors.size), "anchor_move_mean": _mean(anchors),
            "anchor_move_p90": _quantile(anchors, 0.9), "anchor_move_max": float(anchors.max()) if anchors.size
            else None,
        }
        out["safety"] = self.safety(action_names, capped)
        return out

    def safety(self, action_names: Sequence[str] | None = None, capped: bool = True) -> dict:
        """|g − r| per action dim (p50/p90/max), the share of guided flow steps where `guidance.max_norm` bound
        (None without a cap, or without guided steps) and the largest move with the state it happened at."""
        moves = np.concatenate(self.abs_moves) if self.abs_moves else np.zeros((0, 0, 0))
        per_dim = []
        if moves.size:
            flat = moves.reshape(-1, moves.shape[-1])
            for d in range(flat.shape[1]):
                per_dim.append({"dim": d, "name": action_names[d] if action_names and d < len(action_names) else
                                None, "p50": float(np.quantile(flat[:, d], 0.5)),
                                "p90": float(np.quantile(flat[:, d], 0.9)), "max": float(flat[:, d].max())})
        return {"per_dim": per_dim, "states": int(moves.shape[0]),
                "clip_share": self.clipped_steps / self.guided_steps if self.guided_steps and capped else None,
                "capped": capped,
                "clipped_steps": self.clipped_steps, "guided_steps": self.guided_steps,
                "non_finite_steps": self.non_finite_steps, "largest_move": self.largest}


# ------------------------------------------------------------------------------------------------ the rule
@dataclass(frozen=True)
class SelectionRule:
    max_overshoot: float = 0.25  # on the mean overshoot
    max_anchor_move: float = 0.25  # × the median held-out window gap ‖h − r‖ (action units)
    tie_tolerance: float = 0.01  # in gap-closed units

    def __post_init__(self):
        for name in ("max_overshoot", "max_anchor_move", "tie_tolerance"):
            if not getattr(self, name) >= 0:
                raise TuningError(f"`--{name}` must be ≥ 0, got {getattr(self, name)}.")

    def text(self) -> str:
        return (f"maximise the mean share of the human−robot gap closed on held-out windows, subject to mean "
                f"overshoot ≤ {self.max_overshoot:g} and mean anchor move ≤ {self.max_anchor_move:g} × the median "
                f"held-out window gap ‖h − r‖ (action units; not checked without held-out anchors); feasible "
                f"candidates within {self.tie_tolerance:g} of the best are tied and the smallest λ wins (then the "
                f"schedule listed first); λ = 0 (the base) is always a candidate")

    def violations(self, summary: dict, typical_gap: float | None) -> list[str]:
        """Why a candidate is infeasible (empty: feasible)."""
        out = []
        over = summary.get("overshoot_mean")
        if over is not None and over > self.max_overshoot:
            out.append(f"mean overshoot {over:.3g} > {self.max_overshoot:g}")
        move = summary.get("anchor_move_mean")
        if move is not None and typical_gap is not None:
            limit = self.max_anchor_move * typical_gap
            if move > limit:
                out.append(f"mean anchor move {move:.3g} > {self.max_anchor_move:g} × window gap {typical_gap:.3g} "
                           f"= {limit:.3g}")
        return out

    def select(self, candidates: Sequence[Candidate], summaries: Sequence[dict], typical_gap: float | None) -> int:
        """The index of the chosen candidate (a λ = 0 candidate must be among them: it is always feasible)."""
        if len(candidates) != len(summaries) or not candidates:
            raise TuningError("The grid is empty: nothing to choose from.")
        feasible = [i for i, s in enumerate(summaries) if not self.violations(s, typical_gap)]
        if not feasible:
            raise TuningError("No candidate satisfies the rule; include λ = 0 (the base) in the grid.")
        score = lambda i: summaries[i].get("gap_closed_mean") or 0.0  # noqa: E731  (no windows: 0)
        best = max(score(i) for i in feasible)
        tied = [i for i in feasible if score(i) >= best - self.tie_tolerance]
        return min(tied, key=lambda i: (candidates[i].weight, i))
