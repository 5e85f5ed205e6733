"""The work folder of a conversion (`.<name>.prefflow-work` beside the output): what makes it resumable.

It holds the plan the conversion was started with (`plan.json`) and one file of robot chunks per finished takeover
episode (`units/<unit>.npz`). Every file is written atomically, so a kill leaves either a finished unit or none;
`--resume` skips the finished ones and refuses a work folder made with other settings.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..atomic import write_npz, write_text
from .pairs_config import PairsConfig, PairsError
from .plan import Unit
from .sources import Source
from .windows import chunk_at, pair_seed

WORK_FORMAT = 1
KILL_AFTER_ENV = "PREFFLOW_PAIRS_KILL_AFTER_UNITS"  # test hook: SIGKILL this process after N finished episodes


def plan_fingerprint(plan_record: dict) -> str:
    return hashlib.sha256(json.dumps(plan_record, sort_keys=True, default=str).encode()).hexdigest()[:16]


def open_work_folder(work: Path, plan_record: dict, overwrite: bool) -> str:
    """Create `work` (or check that it belongs to this same conversion) and return the plan's id."""
    plan_id = plan_fingerprint(plan_record)
    if work.exists() and overwrite:
        shutil.rmtree(work)
    (work / "units").mkdir(parents=True, exist_ok=True)
    plan_file = work / "plan.json"
    if plan_file.is_file():
        old = json.loads(plan_file.read_text())
        if old.get("plan_id") != plan_id:
            diff = [k for k in plan_record if old.get("plan", {}).get(k) != plan_record[k]]
            raise PairsError(f"`--resume`: {work} belongs to a conversion with different settings ({', '.join(diff)}"
                             "). Re-run with the same arguments, or pass `--overwrite=true` to start over.")
    else:
        write_text(plan_file, json.dumps({"plan_id": plan_id, "plan": plan_record}, indent=1, default=str))
    return plan_id


def unit_file(work: Path, unit: Unit) -> Path:
    return work / "units" / f"{unit.name}.npz"


def load_unit(work: Path, unit: Unit) -> dict | None:
    """A finished unit's arrays (starts, seeds, human, robot), or None if it has to be (re)done."""
    path = unit_file(work, unit)
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            data = {key: z[key] for key in z.files}
    except Exception:  # noqa: BLE001 - a torn file is redone
        return None
    if list(data.get("starts", [])) != list(unit.starts):
        return None
    return data


def sample_units(cfg: PairsConfig, takeovers: Source, units: Sequence[Unit], work: Path, sampler, cameras,
                 rank: int, progress: bool) -> dict:
    """Sample the robot chunks of `units` (this process's shard) and save one file per episode."""
    from tqdm import tqdm

    k, d = cfg.scored_steps, cfg.scored_offset
    by_episode = {ep.episode: ep for ep in takeovers.episodes}
    todo = [u for u in units if load_unit(work, u) is None]
    total = sum(len(u.starts) for u in todo)
    kill_after = int(os.environ.get(KILL_AFTER_ENV, "0") or 0)
    bar = tqdm(total=total, desc=f"robot chunks [process {rank}]", unit="win", position=rank, disable=not progress,
               dynamic_ncols=True, leave=True)
    t0 = time.perf_counter()
    done_units = 0
    for unit in todo:
        ep = by_episode[unit.episode]
        seeds = np.array([pair_seed(cfg.seed, unit.episode, s) for s in unit.starts], dtype=np.int64)
        robot = np.zeros((len(unit.starts), k, sampler.action_dim), dtype=np.float32)
        human = np.stack([chunk_at(ep.actions, s + d, k) for s in unit.starts])  # executed from frame s + d
        bs = max(1, int(cfg.policy.batch_size))
        for b0 in range(0, len(unit.starts), bs):
            starts = unit.starts[b0:b0 + bs]
            items = [takeovers.item(ep.rows[s], unit.episode, s) for s in starts]
            robot[b0:b0 + len(starts)] = sampler.sample(items, seeds[b0:b0 + len(starts)], k, cameras, d)
            bar.update(len(starts))
        write_npz(unit_file(work, unit), starts=np.asarray(unit.starts, dtype=np.int64), seeds=seeds, human=human,
                  robot=robot)
        done_units += 1
        if kill_after and done_units >= kill_after:
            bar.close()
            os.kill(os.getpid(), signal.SIGKILL)
    bar.close()
    return {"windows_sampled": total, "sampling_s": time.perf_counter() - t0}
