"""The four cells of sim v4's multi-cell splits as the policy's cameras see them (docs/images/sim_cells.png).

    python benchmarks/cells_montage.py --task usb --out docs/images/sim_cells.png

One row per cell (wrist | front | side, 64 px, scaled ×3), the same seed in every cell, and the demo split on top.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="usb")
    parser.add_argument("--seed", type=int, default=300_001)
    parser.add_argument("--out", default="sim_cells.png")
    args = parser.parse_args()

    from PIL import Image, ImageDraw

    from lerobot_prefflow.sim.env import PrefFlowInsertionEnv
    from lerobot_prefflow.sim.scene import CAMERAS
    from lerobot_prefflow.sim.tasks import get_split

    rows = []
    for split, cell in (("demo", None), *(("deploy_cells", c) for c in get_split("deploy_cells").cell_names)):
        env = PrefFlowInsertionEnv(task=args.task, split=split, cell=cell)
        obs, _ = env.reset(seed=args.seed)
        env.close()
        row = Image.fromarray(np.concatenate([obs["pixels"][c] for c in CAMERAS], axis=1))
        row = row.resize((row.width * 3, row.height * 3), Image.NEAREST)
        ImageDraw.Draw(row).text((4, 4), f"{split}{'/' + cell if cell else ''}: wrist | front | side", fill=(0, 0, 0))
        rows.append(np.asarray(row))
    Image.fromarray(np.concatenate(rows, axis=0)).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
