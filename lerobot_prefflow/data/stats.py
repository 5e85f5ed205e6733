"""Exact dataset quantiles for pi05's QUANTILES normalisation (still needed on LeRobot 0.7.1).

What LeRobot writes to ``meta/stats.json`` while recording (``save_episode`` → ``aggregate_stats``) is not the
quantiles of the dataset:

* 0.6.1 wrote the frame-weighted *mean* of per-episode quantiles (huggingface/lerobot#4156): tails pulled inwards,
  and a feature constant within an episode (a port-pose estimate, a goal) collapsed to q01 = q99, so pi05's normaliser
  mapped states far outside [-1, 1] and its 256-bin state tokens saturated. Measured on 50 simulated USB demos: tip x
  spans ±29 mm but stats.json said q01 = −10.4 mm, q99 = 7.5 mm; the port estimate's q01 = q99.
* 0.7.1 (lerobot#3804) keeps an *envelope* instead: the min over episodes of the per-episode q01/q10/q50 and the max
  of their q90/q99. Nothing collapses any more, but q01/q99 sit near the dataset's min/max (a per-episode q01 of an
  episode of ≤ 100 frames is that episode's min) and q10/q50/q90 mean nothing. ``benchmarks/lerobot07_stats.py``
  (40 episodes): q01/q99 off by up to 21 % of the feature's range, pi05's [-1, 1] span up to 1.5× too wide, the median
  of a per-episode constant reported as its minimum (50 % of the range off).

LeRobot 0.7.1's own global rule lives only in ``lerobot/scripts/augment_dataset_quantile_stats.py`` (one 5000-bin
histogram per feature over all episodes; within 2e-3 of the range of the exact q01/q99 on that benchmark), and its
CLI always pushes the dataset to the Hub and re-tags it, so it cannot fix a local recording offline.

:func:`write_global_quantiles` therefore still recomputes q01..q99 exactly (``np.quantile`` over every frame of the
numeric 1-D features, read from the parquet files; no video is decoded) and rewrites them in ``meta/stats.json``;
min, max, mean and std, which LeRobot aggregates correctly, are kept.

    python -m lerobot_prefflow.data.stats --root <dataset root>
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..atomic import write_text

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def _numeric_features(info: dict) -> list[str]:
    """Float features stored per frame as a scalar or a vector (LeRobot keeps (A,) stats for chunk features)."""
    return [k for k, f in info["features"].items()
            if f["dtype"] in ("float32", "float64") and len(f["shape"]) == 1]


def global_quantiles(root: str | Path, keys: list[str] | None = None) -> dict[str, dict[str, list]]:
    """Quantiles over every frame of the dataset at ``root``, per numeric feature (default: all of them)."""
    import pyarrow.parquet as pq

    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    keys = keys if keys is not None else _numeric_features(info)
    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no parquet files under {root / 'data'}; is {root} a LeRobotDataset v3 root?")
    columns: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for file in files:
        table = pq.read_table(file, columns=keys)
        for k in keys:
            column = table.column(k).combine_chunks()
            flat = column.flatten() if hasattr(column, "flatten") else column
            columns[k].append(np.asarray(flat.to_numpy(zero_copy_only=False), np.float64).reshape(len(column), -1))
    out = {}
    for k in keys:
        data = np.concatenate(columns[k])
        shape = tuple(info["features"][k]["shape"])
        out[k] = {
            name: np.quantile(data, q, axis=0).reshape(shape).tolist() for name, q in QUANTILES.items()
        }
    return out


def write_global_quantiles(root: str | Path, keys: list[str] | None = None) -> list[str]:
    """Replace the quantiles in ``root/meta/stats.json`` by global ones; returns the features rewritten."""
    root = Path(root)
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    quantiles = global_quantiles(root, keys)
    for key, values in quantiles.items():
        stats.setdefault(key, {}).update(values)
    write_text(stats_path, json.dumps(stats, indent=4))  # a crash never leaves a half-written stats.json
    return sorted(quantiles)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", required=True, help="LeRobotDataset v3 root (the folder holding meta/ and data/)")
    parser.add_argument("--keys", nargs="*", default=None, help="features to fix (default: every numeric one)")
    args = parser.parse_args(argv)
    keys = write_global_quantiles(args.root, args.keys)
    print(f"rewrote global quantiles of {', '.join(keys)} in {Path(args.root) / 'meta' / 'stats.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
