"""The benchmark's stage files: what a stage reads from or writes beside a checkpoint or a dataset (split out of
`pipeline.py`, which re-exports every name here)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lerobot_prefflow.data.schema import ROLE, ROLE_ANCHOR, ROLE_PAIR, SOURCE_EPISODE
from lerobot_prefflow.sim import SIM_VERSION


def mean_grad_norm_per_flow_step(chunks: list) -> list[float] | None:
    """Mean ‖∇F‖ at each flow step over guided chunks' `GuidanceStats` (each episode of a batched chunk counts)."""
    chunks = [c for c in chunks if c.grad_norms]
    if not chunks:
        return None
    import torch

    steps = len(chunks[0].grad_norms)
    return [float(torch.cat([c.grad_norms[i].flatten().float() for c in chunks]).nanmean()) for i in range(steps)]


def deploy_fingerprint(task: str, split_name: str = "deploy") -> str:
    """What a deploy-split episode of `task` depends on beyond its seed: the sim version and the split's settings."""
    from lerobot_prefflow.sim.tasks import get_split

    split = get_split(split_name)
    # Other tasks' bias multiples do not change this task's episodes: resolve this task's into its bias.
    shared = asdict(dataclasses.replace(split, task_bias_scale=()))
    if not shared["cells"]:
        del shared["cells"]  # single-cell splits keep the key they had before cells existed
    resolved = {"sim": SIM_VERSION, "split": shared, "bias": split.bias_for(task).tolist()}
    if split.cells:  # this task's multiple resolved into every cell's bias
        resolved["cell_bias"] = {c: split.bias_for(task, c).tolist() for c in split.cell_names}
    blob = json.dumps(resolved, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def write_deployed_checkpoint(trained: Path, out: Path, flow_steps: int) -> Path:
    """`out` = links to every file of the checkpoint `trained`, with `num_inference_steps` set in its configs."""
    trained = Path(trained).resolve()
    out.mkdir(parents=True)
    for src in sorted(trained.iterdir()):
        dst = out / src.name
        if src.name in ("config.json", "train_config.json"):
            cfg = json.loads(src.read_text())
            (cfg["policy"] if src.name == "train_config.json" else cfg)["num_inference_steps"] = flow_steps
            dst.write_text(json.dumps(cfg, indent=4))
        else:
            # Relative, so the workdir can move; `out` sits at the same depth as the base stage's folders.
            dst.symlink_to(os.path.relpath(src, out.resolve()))
    return out


def _pairs_counts(root: Path) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    import pandas as pd

    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    roles = np.concatenate([pd.read_parquet(f, columns=[ROLE])[ROLE]
                            .map(lambda v: float(np.asarray(v).reshape(-1)[0])).to_numpy()
                            for f in sorted((root / "data").rglob("*.parquet"))])
    return {"pairs": int((roles == ROLE_PAIR).sum()), "anchors": int((roles == ROLE_ANCHOR).sum()),
            "episodes": meta.total_episodes, "frames": meta.total_frames}


def pair_episode_table(root: Path) -> dict[int, tuple[float, int]]:
    """Output episode → (role, source episode) of a pairs dataset (`ROLE_PAIR` or `ROLE_ANCHOR`)."""
    import pandas as pd

    table: dict[int, tuple[float, int]] = {}
    cols = ["episode_index", ROLE, SOURCE_EPISODE]
    for f in sorted((Path(root) / "data").rglob("*.parquet")):
        df = pd.read_parquet(f, columns=cols)
        for ep, role, src in zip(*(df[c] for c in cols), strict=True):
            table.setdefault(int(ep), (float(np.asarray(role).reshape(-1)[0]), int(np.asarray(src).reshape(-1)[0])))
    return table


def episodes_for_data_size(root: Path, n_takeover_episodes: int) -> list[int]:
    """Pairs-dataset episodes made from the first n takeover episodes, plus every anchor episode."""
    return sorted(ep for ep, (role, src) in pair_episode_table(root).items()
                  if role == ROLE_ANCHOR or (role == ROLE_PAIR and src < n_takeover_episodes))


def _last_metrics(log: Path) -> dict:
    """The last `key:value` metrics line lerobot-train logged."""
    lines = [line for line in log.read_text().splitlines() if " loss:" in line and "step:" in line]
    if not lines:
        return {}
    metrics = {}
    # The line starts with the logger's "file.py:line" prefix; the metrics begin at "step:".
    line = lines[-1][lines[-1].index("step:"):]
    for token in line.split(" "):
        if ":" in token:
            key, _, value = token.partition(":")
            try:
                metrics[key] = float(value.rstrip("%"))
            except ValueError:
                continue
    return metrics


def typed_config(scorer_config: Path, path: Path, policy_type: str) -> Path:
    """The scorer's training config as one of `policy_type` (`qgf`, `prefflow_temporal`), written to `path`: the
    variant trains with the scorer's own settings (network, steps, batch, learning rate); only what its type changes
    differs (policies/qgf: the objective; policies/prefflow_temporal: the scorer's architecture)."""
    config = json.loads(Path(scorer_config).read_text())
    config["policy"]["type"] = policy_type
    path.write_text(json.dumps(config, indent=2))
    return path
