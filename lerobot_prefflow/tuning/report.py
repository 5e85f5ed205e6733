"""`tuning.json`, the printed tables, and writing the choice into a checkpoint."""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections.abc import Sequence
from pathlib import Path

from ..atomic import write_text
from ..guidance_config import nest_flat_fields
from .grid import GridResult
from .metrics import Candidate, SelectionRule, TuningError

TUNING_FILE = "tuning.json"
TUNING_FORMAT = 2  # 2: the settings of a candidate (and the choice) are its `guidance` (GuidanceConfig fields)


def tuning_record(result: GridResult, rule: SelectionRule, chosen: int, *, scorer: str, holdout: dict,
                  previous: dict, checks: dict, lambdas: Sequence[float], schedules: Sequence[str]) -> dict:
    """What `tuning.json` holds: the grid, every candidate's metrics, the rule, the choice, the held-out set."""
    cands = []
    for c, s in zip(result.candidates, result.summaries, strict=True):
        cands.append({"label": c.label, "guidance": c.config_fields(), "schedule_name": c.schedule_name, **s,
                      "feasible": not rule.violations(s, result.typical_gap),
                      "violations": rule.violations(s, result.typical_gap)})
    choice = result.candidates[chosen]
    return {
        "format": TUNING_FORMAT, "tool": "prefflow-tune", "scorer": scorer,
        "grid": {"lambdas": list(lambdas), "schedules": list(schedules)},
        "rule": {"text": rule.text(), **dataclasses.asdict(rule)},
        "holdout": {**holdout, "windows_evaluated": result.n_windows, "anchors_evaluated": result.n_anchors,
                    "median_window_gap": result.typical_gap,
                    "median_window_gap_normalised": result.typical_gap_normalised},
        "heldout_pair_metrics": result.pair_metrics,
        "candidates": cands,
        "choice": {"label": choice.label, "guidance": choice.config_fields(), "index": chosen,
                   "gap_closed_mean": result.summaries[chosen]["gap_closed_mean"]},
        # the choice's safety view (every candidate's is in "candidates"); none when guidance is off
        "safety": result.summaries[chosen]["safety"] if choice.weight != 0 else None,
        "previous": previous,
        "checks": {**checks, "robot_chunk_reproduction_max_abs": result.robot_chunk_reproduction},
        "units": {"gap_closed, overshoot, drift": "ratios in the base's normalised action coordinates",
                  "anchor moves, window gaps, safety view": "action units (the base's postprocessor)"},
    }


def format_table(result: GridResult, rule: SelectionRule, chosen: int | None = None) -> str:
    def f(x, spec=".3f"):
        return "-" if x is None else format(x, spec)

    head = f"{'candidate':<22} {'gap closed':>10} {'median':>7} {'overshoot':>9} {'drift':>7} {'anchor move':>11} " \
           f"{'clip share':>10}  feasible"
    lines = [head, "-" * len(head)]
    for i, (c, s) in enumerate(zip(result.candidates, result.summaries, strict=True)):
        bad = rule.violations(s, result.typical_gap)
        mark = " <- chosen" if i == chosen else ""
        lines.append(f"{c.label:<22} {f(s['gap_closed_mean']):>10} {f(s['gap_closed_median']):>7} "
                     f"{f(s['overshoot_mean']):>9} {f(s['drift_mean']):>7} {f(s['anchor_move_mean'], '.4g'):>11} "
                     f"{f(s['safety']['clip_share']):>10}  {'yes' if not bad else 'no: ' + '; '.join(bad)}{mark}")
    return "\n".join(lines)


def format_safety(safety: dict) -> str:
    lines = [f"{'action dim':<16} {'p50 |g−r|':>10} {'p90 |g−r|':>10} {'max |g−r|':>10}"]
    for d in safety["per_dim"]:
        name = f"{d['dim']}" + (f" ({d['name']})" if d.get("name") else "")
        lines.append(f"{name:<16} {d['p50']:>10.4g} {d['p90']:>10.4g} {d['max']:>10.4g}")
    share = safety["clip_share"]
    if not safety.get("capped", True):
        lines.append("guidance.max_norm: not set (nothing caps a flow step's guidance)")
    else:
        lines.append("guidance.max_norm binds on " + ("- (no guided flow steps)" if share is None else
                                                       f"{share:.1%} of guided flow steps "
                                                       f"({safety['clipped_steps']}/{safety['guided_steps']})"))
    big = safety.get("largest_move")
    if big:
        lines.append(f"largest move: {big['value']:.4g} on dim {big['dim']}, chunk step {big['chunk_step']}, at the "
                     f"{big['role']} of episode {big['episode']} frame {big['frame']}")
    return "\n".join(lines)


def write_choice(checkpoint: Path, candidate: Candidate, record: dict) -> None:
    """Write the chosen settings into `checkpoint/config.json`'s `guidance` and `tuning.json` beside it, each
    atomically, after checking that the new config still loads (with its policy type's own loader, which migrates
    an older config.json; its flat guidance fields are nested here first, so none is left stale)."""
    from lerobot.configs.policies import PreTrainedConfig

    config_path = checkpoint / "config.json"
    config, _ = nest_flat_fields(json.loads(config_path.read_text()))
    config["guidance"] = {**(config.get("guidance") or {}), **candidate.config_fields()}
    text = json.dumps(config, indent=4)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "config.json").write_text(text)
        try:
            PreTrainedConfig.get_choice_class(config["type"]).from_pretrained(tmp)
        except Exception as err:  # noqa: BLE001
            raise TuningError(f"The tuned config would not load ({err}); {config_path} is unchanged.") from err
    write_text(checkpoint / TUNING_FILE, json.dumps(record, indent=1, default=str))
    write_text(config_path, text)
