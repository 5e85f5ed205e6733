"""Choosing λ and the guidance schedule from held-out takeovers, without a robot (`prefflow-tune`).

At every takeover window the human showed what the chunk should have been, so a held-out window is a test case:
r = the base's chunk at the window's first observation (λ = 0), h = the human's chunk, g = the guided chunk from
*the same noise* as r (paired, so g − r is guidance alone, not a new sample). Per window, with d = h − r and
m = g − r over the scored window [o, o + K) (o = `scored_offset`):

    gap_closed = <m, d> / ‖d‖²             the share of the human − robot gap closed along it (1: all of it)
    overshoot  = max(0, gap_closed − 1)    past the human
    drift      = ‖m − gap_closed·d‖ / ‖d‖   the part of the move orthogonal to the correction, per unit gap

On demo anchors (no correction needed) the move itself is the cost: `anchor_move` = ‖g − r‖ over the window.

Units. gap_closed, overshoot and drift are ratios computed in the base's normalised action coordinates (where the
scorer was trained and guidance acts, so no action dim dominates by its units); anchor moves, window gaps and the
safety view are in action units (the base's postprocessor unnormalises both chunks before they are subtracted).

Selection rule (`SelectionRule`; λ = 0, the base, is always a candidate): among candidates whose mean overshoot is
≤ `max_overshoot` and whose mean anchor move is ≤ `max_anchor_move` × the median window gap ‖h − r‖ (action units;
unchecked when the held-out set has no anchors), take the largest mean gap closed; every feasible candidate within
`tie_tolerance` of it counts as tied and the smallest λ wins (then the schedule listed first). So guidance is
switched on only if it closes more than `tie_tolerance` of the gap on data the scorer never saw.

The package: `metrics.py` (candidates, the pure per-window metrics and the rule, tested on closed-form cases in
tests/test_tuning.py), `grid.py` (the paired grid run over a held-out pairs dataset), `checks.py` (what is checked
before a held-out set is trusted) and `report.py` (tuning.json, the tables, writing the choice).
"""

from .checks import check_no_overlap, check_same_base, training_pairs_meta
from .grid import (
    GridResult,
    HeldOutRows,
    PairScores,
    heldout_pair_metrics,
    pair_scores,
    present,
    row_noise,
    run_grid,
    select_rows,
)
from .metrics import (
    MIN_GAP,
    Candidate,
    CandidateAccumulator,
    SelectionRule,
    TuningError,
    anchor_move,
    gap_metrics,
    make_grid,
    parse_lambdas,
    parse_schedules,
)
from .report import TUNING_FILE, TUNING_FORMAT, format_safety, format_table, tuning_record, write_choice

__all__ = [
    "MIN_GAP", "TUNING_FILE", "TUNING_FORMAT", "Candidate", "CandidateAccumulator", "GridResult", "HeldOutRows",
    "PairScores", "SelectionRule", "TuningError", "anchor_move", "check_no_overlap", "check_same_base",
    "format_safety", "format_table", "gap_metrics", "heldout_pair_metrics", "make_grid", "pair_scores",
    "parse_lambdas", "parse_schedules", "present", "row_noise", "run_grid", "select_rows", "training_pairs_meta",
    "tuning_record", "write_choice",
]
