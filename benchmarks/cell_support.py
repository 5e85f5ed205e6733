"""Is a split's needed correction within the base's support? The demos' actions at the rim against each cell's.

    python benchmarks/cell_support.py --demos <demos dataset root> --task usb [--split deploy_cells] [--json x.json]

A base trained on the demos samples near what the demos did. At the rim (tip < `--rim` above the board) the demos'
x/y targets in the detector frame sit around 0 (the expert aims at the true port, the demo detector is unbiased).
At deploy the true port sits at −bias in the detector frame, so an action inserts if it lies within the clearance
of −bias (`misalignment` < c, yaw aside). Per cell (or the single-cell split's one bias) this prints the share of
rim demo actions that would insert (within c of the needed point: the tilt has support there) and that would be
well centred (within c/2: the fully corrected aim), beside the same shares around the demo's own target.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import existing_path  # noqa: E402


def rim_actions(root: Path, rim: float) -> np.ndarray:
    import pandas as pd

    states, actions = [], []
    for f in sorted((root / "data").rglob("*.parquet")):
        df = pd.read_parquet(f, columns=["observation.state", "action"])
        states += list(df["observation.state"])
        actions += list(df["action"])
    states, actions = np.stack(states), np.stack(actions)
    return actions[states[:, 2] < rim]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", required=True, type=existing_path,
                        help="root of a demos dataset (prefflow-sim demos)")
    parser.add_argument("--task", default="usb")
    parser.add_argument("--split", default="deploy_cells")
    parser.add_argument("--rim", type=float, default=0.005, help="tip height below which a frame is at the rim (m)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    from lerobot_prefflow.sim.tasks import get_split, get_task

    c = get_task(args.task).clearance
    split = get_split(args.split)
    a = rim_actions(args.demos, args.rim)[:, :2]
    targets = {name: -split.bias_for(args.task, name)[:2] for name in split.cell_names} or \
        {args.split: -split.bias_for(args.task)[:2]}
    targets = {"demo's own target": np.zeros(2), **targets}
    rows = []
    for name, need in targets.items():
        off = np.abs(a - need).max(1)
        rows.append({"where": name, "needed_mm": (1e3 * need).tolist(), "inserts": float(np.mean(off < c)),
                     "centred": float(np.mean(off < c / 2))})
    print(f"{len(a)} rim frames of {args.demos}; x, y spread {1e3 * a.std(0)} mm; clearance {1e3 * c:g} mm\n")
    print("| needed point | x, y (mm) | rim demo actions within c (would insert) | within c/2 (centred) |\n"
          "|---|---|---|---|")
    for r in rows:
        print(f"| {r['where']} | {r['needed_mm'][0]:+.2f}, {r['needed_mm'][1]:+.2f} | {100 * r['inserts']:.1f} % | "
              f"{100 * r['centred']:.1f} % |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": {k: str(v) for k, v in vars(args).items()}, "rim_frames": len(a), "rows": rows}, f,
                      indent=2)


if __name__ == "__main__":
    main()
