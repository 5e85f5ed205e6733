"""A finished task's results, kept beside the report (`<docs>/tasks/<task>.json`) so that they outlive the workdir.

The stage caches under the workdir hold gigabytes (datasets, checkpoints) and live outside the checkout; a task's
results (every episode's outcome, the validation choices, its stages' times) are a few hundred kilobytes and can be
committed. A run whose workdir was lost (a new machine, a full disk cleaned up) then builds only the tasks without a
record, and the report of a training seed can be assembled over several working sessions. A record is reused only
for the same preset (every field but its task list, the training seed included); anything else rebuilds the task
and replaces the record.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from .. import atomic
from .presets import Preset, preset_defaults
from .report import code_version

RECORDS = "tasks"
logger = logging.getLogger("prefflow-bench")


def record_path(docs: Path, task: str) -> Path:
    return Path(docs) / RECORDS / f"{task}.json"


def _plain(value):
    """As JSON reads it back (tuples become lists), so a record's preset compares equal to the preset that wrote it."""
    return json.loads(json.dumps(value, default=str))


def _task_settings(preset: dict) -> dict:
    """What a task's results depend on: the preset less its task list (a run of a subset reuses the others' records);
    a setting the record predates counts as its default."""
    return {k: v for k, v in {**preset_defaults(), **_plain(preset)}.items() if k != "tasks"}


def save_task_record(docs: Path, preset: Preset, task: str, result: dict, stage_seconds: dict,
                     workdir: Path) -> Path:
    """Write `task`'s results and its stages' times (`stage_seconds` may hold other tasks' stages: only those under
    `workdir/task` are kept); its videos are copied beside the report and named relative to `docs`."""
    docs = Path(docs)
    result = dict(result)
    videos = []
    for video in result.get("videos", []):
        source = Path(video)
        if source.is_absolute():
            (docs / "videos").mkdir(parents=True, exist_ok=True)
            shutil.copy(source, docs / "videos" / source.name)
            video = f"videos/{source.name}"
        videos.append(video)
    result["videos"] = videos
    own = {path: rec for path, rec in stage_seconds.items() if Path(path).is_relative_to(Path(workdir) / task)}
    record = {"task": task, "preset": preset.to_dict(), "code": code_version(), "result": result,
              "stage_seconds": own}
    path = record_path(docs, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, json.dumps(_plain(record), indent=1) + "\n")
    return path


def load_task_record(docs: Path, preset: Preset, task: str) -> dict | None:
    """`task`'s record when it was written for this very preset; None when there is none or it is for another one."""
    path = record_path(docs, task)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        logger.warning("%s is unreadable (%s): rebuilding task %s", path, err, task)
        return None
    mine, theirs = _task_settings(preset.to_dict()), _task_settings(record.get("preset", {}))
    if record.get("task") != task or mine != theirs:
        changed = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        logger.info("%s was written for another preset (differs in %s): rebuilding task %s",
                    path, ", ".join(changed) or "its task", task)
        return None
    return record
