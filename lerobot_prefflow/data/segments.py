"""Joins: where one correction ends and the next begins inside an unbroken run of flagged frames.

In continuous DAgger recording (`lerobot-rollout --strategy.type=dagger --strategy.record_autonomous=true`) PAUSED
ticks are not recorded, so a correction, a pause and a second correction form one run of `intervention = True`
frames, and nothing in the data marks the join: timestamps are `frame_index / fps`, and a human who holds still
while paused leaves no state jump either. A window across a join would pair actions from before and after an
unrecorded stretch of time. So the converter cuts runs at *cuts* (frames where a new segment begins) from two
sources, and windows never cross a cut:

1. `--takeovers.segments_file=<file>`: a JSON-lines sidecar, when the recording setup logs its pauses. Two formats:
   - generic, one line per dataset episode: `{"episode": 3, "cuts": [120, 245]}` (episode-relative frame indices
     where a new segment begins);
   - the simulated human's link log (`<--teleop.link_dir>/human.jsonl`), whose `{"event": "correction", "frames":
     n, "pauses": [[start, end], ...], "answers_at_pauses": [...]}` lines are the ground truth of every correction
     and its pauses. Corrections are matched in order to the dataset's runs of flagged frames; DAgger asks the
     teleoperator once, unrecorded, at each PAUSED → CORRECTING with `smooth_handover` (u = 1 query per part, else
     0), so a run holds `frames − u·parts` frames and the j-th resumed pause cuts it at `answers_at_pauses[j] −
     u·(j + 1)`. u is read off the run lengths; a log that does not fit the dataset is refused.
2. `--takeovers.max_state_step=x`: a cut wherever `observation.state` moves by more than x (max over
   `--takeovers.state_step_dims`, default all) between consecutive recorded frames of a run: more than any control
   step can move it, e.g. after the follower slid to the teleoperator while unrecorded (`smooth_handover=true` with
   a hand that moved during the pause).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .pairs_config import PairsError
from .windows import Segment, takeover_segments


def split_segment(segment: Segment, cuts: Sequence[int]) -> list[Segment]:
    """`segment` cut before each frame in `cuts` (cuts outside (start, end) are ignored)."""
    inner = sorted({int(c) for c in cuts if segment.start < c < segment.end})
    edges = [segment.start, *inner, segment.end]
    return [Segment(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def state_jump_cuts(states: np.ndarray, segment: Segment, max_step: float,
                    dims: Sequence[int] | None = None) -> list[int]:
    """Frames f in (start, end) where max |state[f] − state[f − 1]| over `dims` exceeds `max_step`."""
    s = np.asarray(states[segment.start:segment.end], dtype=np.float64)
    if dims is not None:
        s = s[:, list(dims)]
    if len(s) < 2:
        return []
    steps = np.abs(np.diff(s, axis=0)).max(axis=1)
    return [segment.start + 1 + int(i) for i in np.flatnonzero(steps > max_step)]


def _read_lines(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as err:
        raise PairsError(f"Cannot read the segments file {path}: {err}. It must be JSON lines.") from err


def _generic_cuts(lines: list[dict], path: Path) -> dict[int, list[int]]:
    cuts: dict[int, list[int]] = {}
    for line in lines:
        if "episode" not in line or not isinstance(line.get("cuts"), list):
            raise PairsError(f"{path}: every line must be {{\"episode\": <dataset episode>, \"cuts\": [<frame>, "
                             f"...]}} (or the simulated human's human.jsonl); got {line}.")
        cuts.setdefault(int(line["episode"]), []).extend(int(c) for c in line["cuts"])
    return cuts


def _human_log_cuts(corrections: list[dict], runs: list[tuple[int, Segment]], path: Path) -> dict[int, list[int]]:
    """Cuts from the simulated human's correction log, matched in order to the dataset's runs."""
    resumed = [[p for p in c.get("pauses", []) if len(p) == 2] for c in corrections]
    parts = [1 + len(r) for r in resumed]
    if len(runs) == sum(parts) and len(runs) != len(corrections):
        return {}  # corrections-only recording: every part is its own episode already, nothing is joined
    if len(runs) != len(corrections):
        raise PairsError(f"{path} lists {len(corrections)} corrections ({sum(parts)} parts between pauses) but the "
                         f"takeover dataset has {len(runs)} runs of flagged frames. Give the log of this very "
                         "recording (its --teleop.link_dir) and convert all its episodes.")
    cuts: dict[int, list[int]] = {}
    for c, pauses, n_parts, (episode, run) in zip(corrections, resumed, parts, runs, strict=True):
        unrecorded = int(c["frames"]) - run.length
        if unrecorded < 0 or unrecorded % n_parts or unrecorded // n_parts > 1:
            raise PairsError(f"{path}: the correction at step {c.get('start_step')} of episode {c.get('episode')} "
                             f"answered {c['frames']} actions in {n_parts} parts, but its run in dataset episode "
                             f"{episode} (frames {run.start}-{run.end - 1}) has {run.length} frames. The log does "
                             "not belong to this recording.")
        u = unrecorded // n_parts  # 1 with smooth_handover: one unrecorded query per PAUSED -> CORRECTING
        answers = c.get("answers_at_pauses", [])[:len(pauses)]
        cuts.setdefault(episode, []).extend(run.start + int(a) - u * (j + 1) for j, a in enumerate(answers))
    return cuts


def load_cuts(path: str | Path, episodes, converting_subset: bool) -> dict[int, list[int]]:
    """Cuts per dataset episode from a segments file (`episodes`: the takeover `EpisodeRows`, in order)."""
    path = Path(path)
    lines = _read_lines(path)
    corrections = [line for line in lines if line.get("event") == "correction"]
    if not corrections and any("event" in line for line in lines):
        return {}  # a human log without any correction
    if not corrections:
        return _generic_cuts(lines, path)
    if converting_subset:
        raise PairsError(f"{path} is a correction log of the whole recording; convert all episodes (drop "
                         "--takeovers.episodes) or write a generic segments file ({\"episode\": e, \"cuts\": [...]}).")
    runs = [(ep.episode, seg) for ep in episodes for seg in takeover_segments(ep.flags)]
    return _human_log_cuts(corrections, runs, path)


def find_cuts(takeovers, segments_file: str | None, max_state_step: float | None,
              state_dims: Sequence[int] | None, converting_subset: bool) -> tuple[dict[int, list[int]], dict]:
    """All cuts per episode (sorted, inside runs only) and how many each source found."""
    from_file = load_cuts(segments_file, takeovers.episodes, converting_subset) if segments_file else {}
    cuts: dict[int, set[int]] = {}
    counts = {"joins_from_segments_file": 0, "joins_from_state_jumps": 0}
    for ep in takeovers.episodes:
        runs = takeover_segments(ep.flags)
        inside = {c for c in from_file.get(ep.episode, []) if any(r.start < c < r.end for r in runs)}
        counts["joins_from_segments_file"] += len(inside)
        jumps: set[int] = set()
        if max_state_step is not None:
            for r in runs:
                jumps.update(state_jump_cuts(ep.states, r, max_state_step, state_dims))
        counts["joins_from_state_jumps"] += len(jumps)
        if inside | jumps:
            cuts[ep.episode] = inside | jumps
    counts["joins_split"] = sum(len(c) for c in cuts.values())
    return {e: sorted(c) for e, c in cuts.items()}, counts
