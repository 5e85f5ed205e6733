"""The work folder of a conversion (`.<name>.prefflow-work` beside the output): what makes it resumable.

It holds the plan the conversion was started with (`plan.json`) and one file of robot chunks per finished takeover
episode (`units/<unit>.npz`). Every file is written atomically, so a kill leaves either a finished unit or none;
`--resume` skips the finished ones and refuses a work folder made with other settings.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import signal
import socket
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from ..atomic import write_npz, write_text
from .pairs_config import PairsConfig, PairsError
from .plan import Unit
from .sources import Source
from .windows import chunk_at, pair_seed

WORK_FORMAT = 1
KILL_AFTER_ENV = "PREFFLOW_PAIRS_KILL_AFTER_UNITS"  # test hook: SIGKILL this process after N finished episodes


def lock_path(root: Path) -> Path:
    return root.parent / f".{root.name}.prefflow-lock"


@contextlib.contextmanager
def output_lock(root: Path) -> Iterator[Path]:
    """Hold an exclusive `flock` on `.<name>.prefflow-lock` beside the output for the whole conversion, so that a
    second converter on the same output refuses instead of sharing its work folder. The kernel drops the lock when
    its process dies (a killed run never leaves a stale lock); the file is removed when the holder finishes. flock
    locks are per host: two machines writing one network folder are not kept apart."""
    path = lock_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip()
            os.close(fd)
            raise PairsError(
                f"Another prefflow-pairs ({holder or 'pid unknown'}) is converting into {root}: it holds the lock "
                f"{path}. Wait for it to finish, or stop it and continue its work with `--resume=true`; to convert "
                "anyway, choose another `--output.root`."
            ) from None
        try:  # the holder before us may have removed the file between our open and our lock: lock the new one
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)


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
