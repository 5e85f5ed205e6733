"""A trained pi05_small base shipped inside the package, so that the quick benchmark starts at the takeovers.

`prefflow-bench --preset=quick` loads `shipped_bases/<task>/` (its files checked against the sha256 fingerprint in
its `provenance.json`) instead of training a base (about 20 min on 2 CPU cores); every stage after the base runs
for real. `ship_base.py` is the command that makes one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path

from lerobot_prefflow.package_data import PACKAGE_ROOT
from lerobot_prefflow.sim import SIM_VERSION

logger = logging.getLogger(__name__)
SHIPPED_ROOT = PACKAGE_ROOT / "shipped_bases"
PROVENANCE = "provenance.json"
SHIP_COMMAND = "python -m lerobot_prefflow.experiments.ship_base --preset=main --task={task} --workdir=<dir>"


def fingerprint(folder: Path) -> str:
    """sha256 over the checkpoint's file names and bytes (everything but the provenance file)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in Path(folder).iterdir() if p.is_file() and p.name != PROVENANCE):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def shipped_base_dir(task: str, root: Path = SHIPPED_ROOT) -> Path:
    folder = Path(root) / task
    if not (folder / PROVENANCE).is_file():
        have = sorted(p.parent.name for p in Path(root).glob(f"*/{PROVENANCE}"))
        raise FileNotFoundError(
            f"No shipped base for task {task!r} in {root} (shipped: {', '.join(have) or 'none'}). Run a preset that "
            f"trains its own base (--preset=main), or ship one: {SHIP_COMMAND.format(task=task)}")
    return folder


def provenance(task: str, root: Path = SHIPPED_ROOT) -> dict:
    return json.loads((shipped_base_dir(task, root) / PROVENANCE).read_text())


def shipped_base_inputs(task: str, root: Path = SHIPPED_ROOT) -> dict:
    """The base stage's cache key: which base, and its files' fingerprint (a changed file rebuilds the stage)."""
    return {"shipped_base": task, "sha256": fingerprint(shipped_base_dir(task, root))}


def install_shipped_base(task: str, dest: Path, root: Path = SHIPPED_ROOT) -> dict:
    """Copy the shipped base of `task` into `dest` after checking its fingerprint; returns what the stage records."""
    folder = shipped_base_dir(task, root)
    recorded = provenance(task, root)
    actual = fingerprint(folder)
    if actual != recorded["sha256"]:
        raise ValueError(f"The shipped base {folder} does not match its fingerprint (provenance.json: "
                         f"{recorded['sha256'][:16]}…, files: {actual[:16]}…): reinstall lerobot_policy_prefflow, "
                         f"or rebuild the base with `{SHIP_COMMAND.format(task=task)}`.")
    if recorded.get("sim_version") != SIM_VERSION:  # the weights still load; the task they learnt may have changed
        logger.warning("The shipped %s base was trained on sim version %s, this is %s: rebuild it with `%s` if the "
                       "task changed.", task, recorded.get("sim_version"), SIM_VERSION, SHIP_COMMAND.format(task=task))
    Path(dest).mkdir(parents=True)
    for path in sorted(folder.iterdir()):
        if path.is_file() and path.name != PROVENANCE:
            shutil.copy(path, Path(dest) / path.name)
    return {"shipped_base": task, "sha256": actual, "trained_by": recorded.get("command"),
            "sim_version": recorded.get("sim_version")}


def describe_shipped_base(task: str, root: Path = SHIPPED_ROOT) -> str:
    """One line for the console: which base the run reuses and how it was made."""
    record = provenance(task, root)
    data, training = record.get("data", {}), record.get("training", {})
    return (f"base:    reused, not trained: {task}'s pi05_small shipped in the package ({data.get('demos')} demos, "
            f"{training.get('steps')} steps, preset {record.get('preset')}, sha256 {record['sha256'][:12]}…); "
            f"provenance in {shipped_base_dir(task, root) / PROVENANCE}")
