"""What a conversion will do: which takeover windows become pairs and which demo frames become anchors."""

from __future__ import annotations

from dataclasses import dataclass

from .segments import split_segment
from .sources import Source
from .windows import Segment, anchor_starts, segment_windows, takeover_segments


@dataclass
class Unit:
    """One takeover episode with ≥ 1 window: the unit of sharding and resume."""

    episode: int
    starts: list[int]

    @property
    def name(self) -> str:
        return f"takeover_ep{self.episode:06d}"


@dataclass
class Plan:
    units: list[Unit]
    segments: dict[int, list[Segment]]
    anchors: dict[int, list[int]]
    stats: dict


def make_plan(takeovers: Source, demos: Source | None, scored_steps: int, stride: int, demo_stride: int,
              scored_offset: int = 0, cuts: dict[int, list[int]] | None = None) -> Plan:
    """Every complete window of every takeover segment, and every demo frame with a complete chunk.

    A window starting at frame s spans frames [s, s + d + K) (d = `scored_offset`): the observation at s and the K
    actions from s + d. Runs of flagged frames are first cut at `cuts` (joins, see `segments.py`).
    """
    span = scored_offset + scored_steps
    cuts = cuts or {}
    units, segments = [], {}
    n_corr_only = n_mixed = n_autonomous = 0
    short = []
    for ep in takeovers.episodes:
        runs = takeover_segments(ep.flags)
        segs = [part for run in runs for part in split_segment(run, cuts.get(ep.episode, []))]
        segments[ep.episode] = segs
        if not segs:
            n_autonomous += 1
        elif len(runs) == 1 and runs[0].length == len(ep.flags):
            n_corr_only += 1
        else:
            n_mixed += 1
        starts = [w for s in segs for w in segment_windows(s, span, stride)]
        short += [s for s in segs if s.length < span]
        if starts:
            units.append(Unit(ep.episode, starts))
    anchors = {}
    demo_short = 0
    if demos is not None:
        for ep in demos.episodes:
            a = anchor_starts(len(ep.frames), span, demo_stride)
            if a:
                anchors[ep.episode] = a
            else:
                demo_short += 1
    lengths = [s.length for segs in segments.values() for s in segs]
    stats = {
        "takeover_episodes": len(takeovers.episodes), "corrections_only_episodes": n_corr_only,
        "mixed_episodes": n_mixed, "episodes_without_takeover": n_autonomous,
        "episodes_with_pairs": len(units), "segments": len(lengths), "segment_lengths": lengths,
        "takeover_frames": int(sum(lengths)), "windows": sum(len(u.starts) for u in units),
        "segments_shorter_than_k": len(short), "frames_in_short_segments": int(sum(s.length for s in short)),
        "demo_episodes": len(demos.episodes) if demos is not None else 0,
        "demo_episodes_with_anchors": len(anchors), "demo_episodes_shorter_than_k": demo_short,
        "anchors": sum(len(a) for a in anchors.values()),
    }
    return Plan(units, segments, anchors, stats)
