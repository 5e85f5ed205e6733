"""What LeRobot 0.7.1 writes to ``meta/stats.json``, measured on tiny offline datasets (CPU, a few seconds).

(a) Quantiles of a feature that is constant within each episode but differs across episodes (a goal / port
    estimate), and of two varying ones, against exact ``np.quantile`` over all frames. Four rules:
      * ``0.7.1 stats.json``: what ``save_episode`` / ``finalize`` write (``aggregate_stats`` keeps an envelope:
        the min of the per-episode q01/q10/q50 and the max of the per-episode q90/q99);
      * ``0.7.1 augment``: ``augment_dataset_quantile_stats.compute_quantile_stats_for_dataset`` (one running
        5000-bin histogram per feature across all episodes);
      * ``0.6.1 rule``: the frame-weighted mean of the per-episode quantiles (lerobot#4156), recomputed from the
        per-episode stats 0.7.1 stores in ``meta/episodes``;
      * ``exact``: ``np.quantile`` over every frame (what ``lerobot_prefflow.data.stats`` computes).
    Errors are in units of the feature's range (max - min over the dataset).
(b) An (N, K, A) = (N, 10, 4) feature with a 1-frame and a 3-frame episode: does ``save_episode`` / ``finalize``
    work without the pairs writer's single-frame stats swap, and are the stats (A,) shaped?

    HF_HUB_OFFLINE=1 nice python benchmarks/lerobot07_stats.py
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
EPISODES, SEED = 40, 0
NAMES = ["ramp", "goal", "noise"]


def goal_dataset(root: Path):
    """EPISODES episodes of 20..60 frames; state = [ramp within the episode, per-episode goal, gaussian noise]."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(SEED)
    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": NAMES},
        "action": {"dtype": "float32", "shape": (1,), "names": ["a"]},
    }
    ds = LeRobotDataset.create(repo_id="local/goals", fps=10, features=features, root=root, use_videos=False)
    frames = []
    for _ in range(EPISODES):
        goal, length = rng.normal(0.0, 1.0), int(rng.integers(20, 61))
        for i in range(length):
            state = np.array([goal + 0.05 * i, goal, rng.normal()], np.float32)
            frames.append(state)
            ds.add_frame({"observation.state": state, "action": state[:1] * 2, "task": "reach"})
        ds.save_episode()
    ds.finalize()
    return ds, np.stack(frames).astype(np.float64)


def rule_061(root: Path, key: str) -> dict[str, np.ndarray]:
    """0.6.1's `aggregate_feature_stats` quantiles: per-episode quantiles averaged with the episode lengths."""
    import pandas as pd

    eps = pd.concat([pd.read_parquet(f) for f in sorted((root / "meta" / "episodes").rglob("*.parquet"))])
    counts = np.concatenate([np.asarray(c, np.float64) for c in eps[f"stats/{key}/count"]])
    return {name: (np.stack([np.asarray(v, np.float64) for v in eps[f"stats/{key}/{name}"]])
                   * counts[:, None]).sum(0) / counts.sum() for name in QUANTILES}


def part_a(tmp: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts.augment_dataset_quantile_stats import compute_quantile_stats_for_dataset

    root = tmp / "goals"
    _, frames = goal_dataset(root)
    key = "observation.state"
    exact = {name: np.quantile(frames, q, axis=0) for name, q in QUANTILES.items()}
    span = frames.max(0) - frames.min(0)
    written = {n: np.asarray(v) for n, v in json.loads((root / "meta" / "stats.json").read_text())[key].items()}
    augment = compute_quantile_stats_for_dataset(LeRobotDataset("local/goals", root=root), skip_images=True)[key]
    rules = {"0.7.1 stats.json": written, "0.7.1 augment": augment, "0.6.1 rule": rule_061(root, key)}

    print(f"\n(a) {EPISODES} episodes, {len(frames)} frames; observation.state = {NAMES}; "
          "error = |rule - exact| / (max - min)\n")
    print("| feature | q | exact | " + " | ".join(rules) + " |")
    print("|---|---|---:|" + "---:|" * len(rules))
    for d, name in enumerate(NAMES):
        for q in QUANTILES:
            cells = [f"{rule[q][d]:+.4f} ({abs(rule[q][d] - exact[q][d]) / span[d]:.1e})" for rule in rules.values()]
            print(f"| {name} | {q} | {exact[q][d]:+.4f} | " + " | ".join(cells) + " |")
    print("\nper rule: worst error in units of the range (all quantiles; q01/q99 only, what pi05's QUANTILES mode"
          " uses),\nframes that pi05's normaliser maps outside [-1, 1] per feature, and (q99 - q01) / exact (q99 - q01)"
          " per feature:")
    for label, rule in {"exact": exact, **rules}.items():
        err = max(float(np.max(np.abs(rule[q] - exact[q]) / span)) for q in QUANTILES)
        err_1_99 = max(float(np.max(np.abs(rule[q] - exact[q]) / span)) for q in ("q01", "q99"))
        lo, hi = np.asarray(rule["q01"]), np.asarray(rule["q99"])
        with np.errstate(divide="ignore", invalid="ignore"):
            normed = 2 * (frames - lo) / (hi - lo) - 1
        outside = " ".join(f"{100 * np.mean(np.abs(normed[:, d]) > 1 + 1e-6):5.1f}%" for d in range(len(NAMES)))
        width = " ".join(f"{w:5.2f}" for w in (hi - lo) / (exact["q99"] - exact["q01"]))
        print(f"  {label:18s} all q {err:.1e}   q01/q99 {err_1_99:.1e}   outside [{outside}]   width [{width}]")
    step = {name: np.quantile(frames, q, axis=0, method="inverted_cdf") for name, q in QUANTILES.items()}
    hist_err = max(float(np.max(np.abs(augment[q] - step[q]) / span)) for q in QUANTILES)
    print(f"  0.7.1 augment vs np.quantile(method='inverted_cdf'), the definition its histogram search follows: "
          f"worst {hist_err:.1e} of the range ({hist_err * 5000:.1f} of its 5000 bins)")
    diff = max(float(np.max(np.abs(np.asarray(augment[n]) - written[n]))) for n in ("min", "max", "mean", "std"))
    print(f"  0.7.1 augment's min/max/mean/std vs stats.json's: max |difference| {diff:.1e}")


def chunk_dataset(root: Path, lengths: list[int], swap) -> str:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "chunk": {"dtype": "float32", "shape": (10, 4), "names": None},
    }
    rng = np.random.default_rng(SEED)
    ds = LeRobotDataset.create(repo_id="local/chunks", fps=10, features=features, root=root, use_videos=False)
    try:
        with swap():
            for length in lengths:
                for _ in range(length):
                    ds.add_frame({"observation.state": rng.normal(size=4).astype(np.float32),
                                  "chunk": rng.normal(size=(10, 4)).astype(np.float32), "task": "t"})
                ds.save_episode()
            ds.finalize()
    except Exception as e:  # noqa: BLE001 - the failure is the measurement
        with contextlib.suppress(Exception):
            ds.finalize()
        return f"{type(e).__name__}: {str(e).splitlines()[0][:70]}"
    stats = json.loads((root / "meta" / "stats.json").read_text())["chunk"]
    shapes = sorted({str(tuple(np.shape(v))) for k, v in stats.items() if k != "count"})
    return f"ok, chunk stats shape {', '.join(shapes)}, count {stats['count'][0]}"


def part_b(tmp: Path) -> None:
    import datasets

    datasets.disable_progress_bars()  # loading a dataset in (a) turned them back on
    swaps = {"none (LeRobot 0.7.1 as is)": contextlib.nullcontext}
    from lerobot_prefflow.data.writer import single_frame_stats_fix

    swaps["pairs writer's single_frame_stats_fix"] = single_frame_stats_fix
    print("\n(b) feature `chunk` of shape (10, 4): episodes of the given lengths, save_episode + finalize\n")
    print("| episode lengths | stats swap | result |")
    print("|---|---|---|")
    for lengths in ([1, 3], [3, 1], [1], [3, 3]):
        for label, swap in swaps.items():
            root = tmp / f"chunks_{'_'.join(map(str, lengths))}_{len(label)}"
            print(f"| {lengths} | {label} | {chunk_dataset(root, lengths, swap)} |")


def main() -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    import logging

    import lerobot

    logging.disable(logging.WARNING)
    import datasets

    datasets.disable_progress_bars()
    print(f"LeRobot {lerobot.__version__}")
    tmp = Path(tempfile.mkdtemp(prefix="lerobot07-stats-"))
    try:
        part_a(tmp)
        part_b(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
