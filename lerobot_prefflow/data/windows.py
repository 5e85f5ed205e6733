"""Takeover segments, windows, anchors and per-pair seeds: pure functions over per-frame arrays.

A *segment* is a maximal run of consecutive frames of one episode whose intervention flag is set. A *window* is a
run of K consecutive frames inside one segment (so it never crosses a segment boundary or the episode end); it is
named by its first frame. Windows start every `stride` frames from the segment start.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Segment:
    start: int  # first frame (episode-relative frame index)
    end: int  # one past the last frame

    @property
    def length(self) -> int:
        return self.end - self.start


def intervention_mask(values: Sequence | np.ndarray) -> np.ndarray:
    """Per-frame flags (bool, or float/int with 0/1 as HIL-SERL stores them) → a 1-D bool array."""
    arr = np.asarray(values)
    if arr.ndim > 1:
        arr = arr.reshape(arr.shape[0], -1)[:, 0]
    if arr.dtype == bool:
        return arr.copy()
    arr = arr.astype(np.float64)
    if np.isnan(arr).any():
        raise ValueError("the intervention flag holds NaN values")
    return arr > 0.5


def takeover_segments(flags: Sequence | np.ndarray) -> list[Segment]:
    """Maximal runs of True in `flags` (episode-relative, in order)."""
    mask = intervention_mask(flags)
    if mask.size == 0:
        return []
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.diff(padded)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return [Segment(int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def segment_windows(segment: Segment, scored_steps: int, stride: int = 1) -> list[int]:
    """First frames of every complete K-frame window inside `segment`."""
    if scored_steps <= 0 or stride <= 0:
        raise ValueError(f"K and stride must be > 0, got K={scored_steps}, stride={stride}")
    return list(range(segment.start, segment.end - scored_steps + 1, stride))


def episode_windows(flags: Sequence | np.ndarray, scored_steps: int, stride: int = 1) -> list[int]:
    """First frames of all windows of one episode, in frame order."""
    return [w for seg in takeover_segments(flags) for w in segment_windows(seg, scored_steps, stride)]


def anchor_starts(length: int, scored_steps: int, stride: int = 1) -> list[int]:
    """Frames of a demo episode of `length` frames that have a complete K-step action chunk."""
    if scored_steps <= 0 or stride <= 0:
        raise ValueError(f"K and stride must be > 0, got K={scored_steps}, stride={stride}")
    return list(range(0, length - scored_steps + 1, stride))


def chunk_at(actions: np.ndarray, start: int, scored_steps: int) -> np.ndarray:
    """The K recorded actions from `start` (float32 (K, A)); the caller guarantees the window is complete."""
    chunk = np.asarray(actions[start:start + scored_steps], dtype=np.float32)
    if chunk.shape[0] != scored_steps:
        raise ValueError(f"window at frame {start} has only {chunk.shape[0]} of K={scored_steps} actions")
    return chunk


def pair_seed(base_seed: int, episode: int, frame: int) -> int:
    """The noise seed of the pair at (`episode`, `frame`): a function of those numbers only (not of sharding,
    batching or resume), in [0, 2**52) so that it survives LeRobot's float64 statistics exactly."""
    state = np.random.SeedSequence([int(base_seed), int(episode), int(frame)]).generate_state(2, dtype=np.uint32)
    return ((int(state[0]) << 32) | int(state[1])) & ((1 << 52) - 1)


def length_histogram(lengths: Iterable[int], scored_steps: int) -> list[tuple[str, int]]:
    """Segment-length histogram with bins that make K visible: 1, 2-3, 4-7, ... and the K boundary split."""
    lengths = list(lengths)
    if not lengths:
        return []
    edges = {1}
    e = 2
    while e <= max(lengths):
        edges.add(e)
        e *= 2
    edges.add(scored_steps)
    edges = sorted(edges)
    counts: Counter = Counter()
    for n in lengths:
        lo = max(x for x in edges if x <= n)
        counts[lo] += 1
    rows = []
    for i, lo in enumerate(edges):
        hi = edges[i + 1] - 1 if i + 1 < len(edges) else None
        label = f"{lo}" if hi == lo else (f"{lo}-{hi}" if hi is not None else f"≥{lo}")
        # `scored_steps` here is the frames a window needs (K, or offset + K): say the number, not "K"
        mark = f"  (≥ {scored_steps} frames: has windows)" if lo >= scored_steps else \
            f"  (< {scored_steps} frames: no window)"
        if counts[lo]:
            rows.append((label + mark, counts[lo]))
    return rows


def format_histogram(lengths: Iterable[int], scored_steps: int) -> str:
    rows = length_histogram(lengths, scored_steps)
    if not rows:
        return "  (no takeover segments)"
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"  len {label:<{width}}  {count}" for label, count in rows)
