"""The randomised-label control (paper Table IV) as a pairs-dataset transform: a copy of a pairs dataset in which a
seeded, hashed subset of the pairs has its human and robot chunks swapped, so lerobot-train fits reversed labels
on them with the product's own objective (no policy flag).

`flipped_pairs` picks the pairs by a hash of the dataset index (the frame's global `index`) and seed, so the same
pairs flip in every run with the same seed; seed 0 flips exactly the pairs the old `--policy.label_flip_fraction`
training option flipped (the benchmark's seed), other seeds now pick other pairs. Anchors (role 2) and
outcome rows are never touched. The copy links the videos and copies `meta/` unchanged (the chunk statistics are
not used: the base's action statistics normalise the chunks).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_prefflow.data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, ROLE_PAIR

# The benchmark's scorer variants name the control as these keys (`SCORER_VARIANTS["random_labels"]`); they are
# dataset options, not `--policy.*` flags.
LABEL_FLIP_KEYS = ("label_flip_fraction", "label_flip_seed")
FLIPS_FILE = "prefflow_label_flips.json"


def flipped_pairs(indices: Tensor, fraction: float, seed: int) -> Tensor:
    """Which rows get their label reversed: a fixed hash of the dataset index and `seed`, below `fraction`."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"label_flip_fraction must be in [0, 1], got {fraction}.")
    if fraction <= 0:
        return torch.zeros_like(indices, dtype=torch.bool)
    mixed = (indices.long() * 2654435761 + 12345) % (1 << 32)  # seed 0: the old training option's pairs
    if seed:  # the old option added `seed · 40503`, which moved only pairs near the threshold; mix it in instead
        mixed = ((mixed ^ (seed * 0x9E3779B9 % (1 << 32))) * 0x7FEB352D) % (1 << 32)  # < 2^63: no int64 overflow
    return mixed.double() / float(1 << 32) < fraction


def write_label_flipped_pairs(src: str | Path, dst: str | Path, fraction: float, seed: int = 0) -> dict:
    """`dst` = the pairs dataset `src` with `flipped_pairs(index, fraction, seed)` of its pairs swapped.

    Returns (and writes to `dst/meta/prefflow_label_flips.json`) the fraction, the seed, the pairs and the flipped
    dataset indices. `dst` must not exist.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    src, dst = Path(src).resolve(), Path(dst)
    files = sorted((src / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no parquet files under {src}/data: pass the root of a pairs dataset written by "
                                "`prefflow-pairs`.")
    dst.mkdir(parents=True)
    shutil.copytree(src / "meta", dst / "meta")
    for entry in sorted(src.iterdir()):
        if entry.name not in ("data", "meta"):  # videos (and anything else) unchanged: links
            (dst / entry.name).symlink_to(os.path.relpath(entry, dst.resolve()))
    pairs, flipped = 0, []
    for f in files:
        table = pq.read_table(f)
        index = np.asarray(table.column("index").to_numpy(), dtype=np.int64).reshape(-1)
        role = np.array([float(np.asarray(v).reshape(-1)[0]) for v in table.column(ROLE).to_pylist()])
        is_pair = role == ROLE_PAIR
        flip = flipped_pairs(torch.as_tensor(index), fraction, seed).numpy() & is_pair
        pairs += int(is_pair.sum())
        flipped += index[flip].tolist()
        if flip.any():
            human, robot = (table.column(c).combine_chunks() for c in (HUMAN_CHUNK, ROBOT_CHUNK))
            both = pa.concat_arrays([human, robot])
            rows = np.arange(len(index))
            take_human = np.where(flip, rows + len(index), rows)  # a flipped row's human chunk is its robot chunk
            take_robot = np.where(flip, rows, rows + len(index))
            for name, take in ((HUMAN_CHUNK, take_human), (ROBOT_CHUNK, take_robot)):
                i = table.schema.get_field_index(name)
                table = table.set_column(i, table.schema.field(i), both.take(pa.array(take)))
        out = dst / f.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, out)
    info = {"label_flip_fraction": fraction, "label_flip_seed": seed, "pairs": pairs,
            "flipped": len(flipped), "flipped_indices": sorted(flipped)}
    (dst / "meta" / FLIPS_FILE).write_text(json.dumps(info, indent=2))
    return info
