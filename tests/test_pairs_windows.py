"""Takeover segments, windows, anchors and seeds (pure functions, no LeRobot)."""

import numpy as np
import pytest

from lerobot_prefflow.data.windows import (
    Segment,
    anchor_starts,
    episode_windows,
    format_histogram,
    intervention_mask,
    pair_seed,
    segment_windows,
    takeover_segments,
)

T, F = True, False


def test_segments_mixed_episode_back_to_back_and_touching_the_end():
    flags = [F] * 3 + [T] * 12 + [F] + [T] * 11  # two segments one frame apart; the second ends the episode
    assert takeover_segments(flags) == [Segment(3, 15), Segment(16, 27)]
    assert episode_windows(flags, scored_steps=10) == [3, 4, 5, 16, 17]


def test_corrections_only_episode_is_one_segment():
    assert takeover_segments([T] * 13) == [Segment(0, 13)]
    assert episode_windows([T] * 13, scored_steps=10) == [0, 1, 2, 3]
    assert episode_windows([T] * 10, scored_steps=10) == [0]  # exactly K: one window


def test_segment_shorter_than_k_has_no_window():
    assert episode_windows([F] * 4 + [T] * 9 + [F] * 3, scored_steps=10) == []
    assert episode_windows([F] * 6, scored_steps=10) == []
    assert takeover_segments([]) == []


def test_windows_never_cross_segments():
    flags = [T] * 6 + [F] + [T] * 6  # 12 takeover frames in total, but no 10 consecutive ones
    assert episode_windows(flags, scored_steps=10) == []
    assert episode_windows(flags, scored_steps=3) == [0, 1, 2, 3, 7, 8, 9, 10]


def test_stride():
    assert segment_windows(Segment(2, 20), scored_steps=10, stride=4) == [2, 6, 10]
    assert anchor_starts(12, scored_steps=10) == [0, 1, 2]
    assert anchor_starts(9, scored_steps=10) == []
    assert anchor_starts(30, scored_steps=10, stride=10) == [0, 10, 20]
    with pytest.raises(ValueError):
        segment_windows(Segment(0, 5), scored_steps=0)


def test_hil_serl_float_flags_and_column_shapes():
    flags = np.array([[0.0], [1.0], [1.0], [0.0], [1.0]], dtype=np.float32)  # (T, 1) as HIL-SERL stores it
    assert intervention_mask(flags).tolist() == [F, T, T, F, T]
    assert takeover_segments(flags) == [Segment(1, 3), Segment(4, 5)]
    assert takeover_segments(np.array([[T], [T], [F]])) == [Segment(0, 2)]


def test_pair_seed_depends_only_on_seed_episode_frame():
    assert pair_seed(0, 3, 7) == pair_seed(0, 3, 7)
    seeds = {pair_seed(0, e, f) for e in range(20) for f in range(50)}
    assert len(seeds) == 1000
    assert pair_seed(1, 3, 7) != pair_seed(0, 3, 7)
    assert all(0 <= s < 2**52 for s in seeds)  # exact in LeRobot's float64 stats


def test_histogram_marks_k():
    text = format_histogram([1, 5, 9, 10, 12, 40], scored_steps=10)
    assert "(< 10 frames: no window)" in text and "(≥ 10 frames: has windows)" in text
    # with --scored_offset=1 a window needs 11 frames, and the label says 11, not "K"
    assert "(< 11 frames: no window)" in format_histogram([10, 11], scored_steps=11)
    lines = text.splitlines()
    assert sum(int(line.split()[-1]) for line in lines) == 6


# ----------------------------------------------------------------------------------------------------------------
# Joins (data/segments.py)
# ----------------------------------------------------------------------------------------------------------------
def test_split_segment_and_state_jumps():
    from lerobot_prefflow.data.segments import split_segment, state_jump_cuts

    assert split_segment(Segment(2, 20), [2, 9, 14, 20, 30]) == [Segment(2, 9), Segment(9, 14), Segment(14, 20)]
    states = np.cumsum(np.full((20, 3), 0.001), axis=0)
    states[9:, 0] += 0.5  # a jump between frames 8 and 9 in dim 0 only
    states[4:, 2] += 0.5  # and one between 3 and 4 in dim 2
    assert state_jump_cuts(states, Segment(2, 20), 0.01) == [4, 9]
    assert state_jump_cuts(states, Segment(2, 20), 0.01, dims=[0]) == [9]
    assert state_jump_cuts(states, Segment(5, 20), 0.6) == []


def test_the_simulated_humans_log_cuts_a_joined_run_where_it_paused(tmp_path):
    """A correction answered 20 actions, paused after the 8th (answers_at_pauses) and went on: with LeRobot's smooth
    handover DAgger asked once unrecorded at each PAUSED -> CORRECTING, so the run holds 20 - 2 = 18 frames and the
    second part starts 8 - 1 = 7 frames in. A second correction without a pause is left whole."""
    import json

    from lerobot_prefflow.data.segments import load_cuts
    from lerobot_prefflow.data.sources import EpisodeRows

    flags = np.array([F] * 5 + [T] * 18 + [F] * 4 + [T] * 11 + [F] * 2)
    episodes = [EpisodeRows(0, np.arange(40), np.arange(40), np.zeros((40, 4)), flags)]
    log = [{"event": "episode_start", "episode": 0},
           {"event": "correction", "episode": 0, "frames": 20, "pauses": [[30, 34]], "answers_at_pauses": [8]},
           {"event": "correction", "episode": 0, "frames": 12, "pauses": [], "answers_at_pauses": []}]
    path = tmp_path / "human.jsonl"
    path.write_text("".join(json.dumps(m) + "\n" for m in log))
    assert load_cuts(path, episodes, converting_subset=False) == {0: [5 + 7]}
    # Without smooth handover every answer is a frame: the same log then fits runs of 20 and 12 frames.
    flags0 = np.array([F] * 5 + [T] * 20 + [F] * 4 + [T] * 12)
    assert load_cuts(path, [EpisodeRows(0, np.arange(41), np.arange(41), np.zeros((41, 4)), flags0)], False) \
        == {0: [5 + 8]}
    with pytest.raises(Exception, match="does not belong to this recording"):
        bad = np.array([F] * 5 + [T] * 14 + [F] * 4 + [T] * 11)
        load_cuts(path, [EpisodeRows(0, np.arange(34), np.arange(34), np.zeros((34, 4)), bad)], False)
    with pytest.raises(Exception, match="convert all episodes"):
        load_cuts(path, episodes, converting_subset=True)
    # Corrections-only recording: each part of the paused correction is an episode of its own; nothing to cut.
    parts = [EpisodeRows(e, np.arange(n), np.arange(n), np.zeros((n, 4)), np.ones(n, bool))
             for e, n in enumerate([7, 11, 11])]
    assert load_cuts(path, parts, converting_subset=False) == {}
