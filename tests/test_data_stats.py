"""`write_global_quantiles` replaces LeRobot 0.6.1's averaged per-episode quantiles by quantiles over all frames."""

import json

import numpy as np
import pytest

from lerobot_prefflow.data.stats import QUANTILES, global_quantiles, main, write_global_quantiles


@pytest.fixture()
def goal_dataset(tmp_path):
    """3 episodes; feature `goal` is constant within an episode, `pos` is a ramp: LeRobot's averaging breaks both."""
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


def test_lerobot_quantiles_are_wrong_and_ours_are_global(goal_dataset):
    root, frames = goal_dataset
    lerobot_stats = json.loads((root / "meta" / "stats.json").read_text())["observation.state"]
    expected = {name: np.quantile(frames.astype(np.float64), q, axis=0) for name, q in QUANTILES.items()}
    # The bug this module exists for: a per-episode constant collapses to q01 == q99.
    assert lerobot_stats["q01"][1] == pytest.approx(lerobot_stats["q99"][1])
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


def test_cli_and_missing_data_error(goal_dataset, tmp_path, capsys):
    root, _ = goal_dataset
    assert main(["--root", str(root), "--keys", "action"]) == 0
    assert "rewrote global quantiles of action" in capsys.readouterr().out
    (tmp_path / "empty" / "meta").mkdir(parents=True)
    (tmp_path / "empty" / "meta" / "info.json").write_text(json.dumps({"features": {}}))
    with pytest.raises(FileNotFoundError, match="is .* a LeRobotDataset v3 root"):
        global_quantiles(tmp_path / "empty")
