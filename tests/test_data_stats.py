"""What LeRobot 0.7.1 writes to `meta/stats.json`, and the two fixes we keep on top of it: `write_global_quantiles`
(exact quantiles over all frames instead of LeRobot's per-episode envelope) and the pairs writer's single-frame
stats swap (LeRobot still keeps (K, A) stats for a 1-frame episode of an (N, K, A) feature).
Numbers: `python benchmarks/lerobot07_stats.py`; notes: docs/lerobot_0.7.md."""

import contextlib
import json

import numpy as np
import pandas as pd
import pytest

from lerobot_prefflow.data.stats import QUANTILES, global_quantiles, main, write_global_quantiles


@pytest.fixture()
def goal_dataset(tmp_path):
    """3 episodes; feature `goal` is constant within an episode, `pos` is a ramp."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["pos", "goal"]},
        "action": {"dtype": "float32", "shape": (1,), "names": ["a"]},
    }
    root = tmp_path / "goals"
    ds = LeRobotDataset.create(repo_id="local/goals", fps=10, features=features, root=root, use_videos=False)
    frames = []
    for episode, goal in enumerate((-1.0, 0.0, 3.0)):
        for i in range(20 + 10 * episode):
            state = np.array([goal + 0.1 * i, goal], np.float32)
            frames.append(state)
            ds.add_frame({"observation.state": state, "action": state[:1] * 2, "task": "reach"})
        ds.save_episode()
    ds.finalize()
    return root, np.stack(frames)


def _per_episode(root, key: str, name: str) -> np.ndarray:
    eps = pd.concat([pd.read_parquet(f) for f in sorted((root / "meta" / "episodes").rglob("*.parquet"))])
    return np.stack([np.asarray(v, np.float64) for v in eps[f"stats/{key}/{name}"]])


def test_lerobot_keeps_an_envelope_of_episode_quantiles_and_ours_are_global(goal_dataset):
    root, frames = goal_dataset
    lerobot_stats = json.loads((root / "meta" / "stats.json").read_text())["observation.state"]
    expected = {name: np.quantile(frames.astype(np.float64), q, axis=0) for name, q in QUANTILES.items()}
    # LeRobot 0.7.1 (lerobot#3804): min over episodes of q01/q10/q50, max of q90/q99. If this fails, LeRobot changed
    # its rule (e.g. a global histogram, lerobot#3801): re-measure with benchmarks/lerobot07_stats.py.
    for name in QUANTILES:
        per_episode = _per_episode(root, "observation.state", name)
        envelope = per_episode.min(0) if int(name[1:]) <= 50 else per_episode.max(0)
        np.testing.assert_allclose(lerobot_stats[name], envelope, rtol=1e-12, atol=1e-12)
    # So the per-episode constant no longer collapses (0.6.1 gave q01 == q99 == the frame-weighted mean goal) ...
    np.testing.assert_allclose([lerobot_stats["q01"][1], lerobot_stats["q99"][1]], [-1.0, 3.0], atol=1e-6)
    # ... but its median is reported as the lowest goal (exact: 0), and the ramp's q01 is its min, not its q01.
    assert expected["q50"][1] == 0.0 and lerobot_stats["q50"][1] == pytest.approx(-1.0, abs=1e-6)
    assert lerobot_stats["q01"][0] == pytest.approx(frames[:, 0].min(), abs=1e-6)
    assert lerobot_stats["q01"][0] < expected["q01"][0] - 0.05
    assert not np.allclose(lerobot_stats["q99"], expected["q99"], atol=1e-3)

    assert set(write_global_quantiles(root)) >= {"observation.state", "action"}
    stats = json.loads((root / "meta" / "stats.json").read_text())
    for name in QUANTILES:
        np.testing.assert_allclose(stats["observation.state"][name], expected[name], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(stats["action"][name], 2 * expected[name][:1], rtol=1e-6, atol=1e-6)
    # min / max / mean / std are LeRobot's (correctly aggregated) values, untouched.
    for name in ("min", "max", "mean", "std"):
        assert stats["observation.state"][name] == lerobot_stats[name]

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/goals", root=root)  # what lerobot-train's normaliser reads
    np.testing.assert_allclose(np.asarray(meta.stats["observation.state"]["q99"]), expected["q99"], rtol=1e-6)


def test_lerobot_augment_histogram_is_close_to_ours(goal_dataset):
    """LeRobot 0.7.1's global rule (augment_dataset_quantile_stats, one 5000-bin histogram per feature) agrees with
    the exact step quantile to about a bin; we keep ours because its CLI always pushes to the Hub."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts.augment_dataset_quantile_stats import compute_quantile_stats_for_dataset

    root, frames = goal_dataset
    ours = global_quantiles(root, ["observation.state"])["observation.state"]
    theirs = compute_quantile_stats_for_dataset(LeRobotDataset("local/goals", root=root),
                                                skip_images=True)["observation.state"]
    span = frames.max(0) - frames.min(0)
    for name, q in QUANTILES.items():
        step = np.quantile(frames.astype(np.float64), q, axis=0, method="inverted_cdf")
        assert np.all(np.abs(theirs[name] - step) <= 2 * span / 5000), name
        # against np.quantile's default (linear) definition, what ours writes: within the gap between neighbours
        assert np.all(np.abs(theirs[name] - np.asarray(ours[name])) <= 0.1 + 2 * span / 5000), name


def test_cli_and_missing_data_error(goal_dataset, tmp_path, capsys):
    root, _ = goal_dataset
    assert main(["--root", str(root), "--keys", "action"]) == 0
    assert "rewrote global quantiles of action" in capsys.readouterr().out
    (tmp_path / "empty" / "meta").mkdir(parents=True)
    (tmp_path / "empty" / "meta" / "info.json").write_text(json.dumps({"features": {}}))
    with pytest.raises(FileNotFoundError, match="is .* a LeRobotDataset v3 root"):
        global_quantiles(tmp_path / "empty")


def _chunk_dataset(root, lengths, swap):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {"chunk": {"dtype": "float32", "shape": (10, 4), "names": None}}
    ds = LeRobotDataset.create(repo_id="local/chunks", fps=10, features=features, root=root, use_videos=False)
    chunks = np.random.default_rng(0).normal(size=(sum(lengths), 10, 4)).astype(np.float32)
    rows = iter(chunks)
    try:
        with swap():
            for length in lengths:
                for _ in range(length):
                    ds.add_frame({"chunk": next(rows), "task": "t"})
                ds.save_episode()
    finally:
        with contextlib.suppress(Exception):
            ds.finalize()
    return chunks


def test_single_frame_episode_of_a_chunk_feature_needs_the_writer_swap(tmp_path):
    """LeRobot 0.7.1's `get_feature_stats` still gives (K, A) stats for a 1-frame (1, K, A) episode and (A,) stats
    otherwise, so `aggregate_stats` fails. If the first part stops raising, drop `single_frame_stats_fix`."""
    from lerobot_prefflow.data.writer import single_frame_stats_fix

    with pytest.raises(ValueError, match="same shape"):
        _chunk_dataset(tmp_path / "plain", [1, 3], contextlib.nullcontext)

    chunks = _chunk_dataset(tmp_path / "swapped", [1, 3], single_frame_stats_fix)
    stats = json.loads((tmp_path / "swapped" / "meta" / "stats.json").read_text())["chunk"]
    flat = chunks.reshape(-1, 4).astype(np.float64)
    assert np.shape(stats["mean"]) == np.shape(stats["q01"]) == (4,) and stats["count"] == [4]
    np.testing.assert_allclose(stats["min"], flat.min(0), rtol=1e-6)
    np.testing.assert_allclose(stats["max"], flat.max(0), rtol=1e-6)
    np.testing.assert_allclose(stats["mean"], flat.mean(0), rtol=1e-5, atol=1e-6)
