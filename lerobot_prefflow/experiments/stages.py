"""Cached, resumable pipeline stages.

A stage is a function that writes its result into a fresh folder. Its cache key is a hash of everything it
depends on (its own settings and the keys of the stages it reads), stored beside the result in `stage.json`.
A stage whose folder holds a `stage.json` with the same key is skipped; anything else is (re)built in a temporary
sibling folder and moved into place only when it finished, so an interrupted run never leaves a half-written
result that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..atomic import remove_stale_partials, replace_folder, write_text

logger = logging.getLogger(__name__)
STAGE_FILE = "stage.json"


def stage_key(inputs: dict[str, Any]) -> str:
    blob = json.dumps(inputs, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass
class StageResult:
    name: str
    path: Path
    key: str
    skipped: bool
    info: dict


def _recorded_key(marker: Path) -> str | None:
    try:
        return json.loads(marker.read_text()).get("key")
    except (OSError, ValueError, AttributeError):
        return None


def run_stage(name: str, out_dir: Path, inputs: dict[str, Any], build: Callable[[Path], dict | None],
              force: bool = False) -> StageResult:
    """Run `build(tmp_dir)` unless `out_dir` already holds the result for these `inputs`."""
    out_dir = Path(out_dir)
    key = stage_key(inputs)
    marker = out_dir / STAGE_FILE
    if not force and marker.is_file():
        recorded = json.loads(marker.read_text())
        if recorded.get("key") == key:
            logger.info("stage %s: cached (%s)", name, out_dir)
            return StageResult(name, out_dir, key, True, recorded.get("info", {}))
    tmp = out_dir.with_name(out_dir.name + ".partial")
    remove_stale_partials(out_dir, ("old",))  # a kill between replace_folder's two renames leaves the old result
    if not force and not out_dir.exists() and _recorded_key(tmp / STAGE_FILE) == key:
        # killed after the build finished, before its folder was moved into place: the result is complete
        logger.info("stage %s: finished before an interruption; moving it into place (%s)", name, out_dir)
        replace_folder(tmp, out_dir)
        return StageResult(name, out_dir, key, True, json.loads((out_dir / STAGE_FILE).read_text()).get("info", {}))
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    logger.info("stage %s: building %s", name, out_dir)
    start = time.time()
    info = build(tmp) or {}
    info["seconds"] = round(time.time() - start, 1)
    # written last and atomically: a `.partial` folder holding it holds a finished build
    write_text(tmp / STAGE_FILE, json.dumps({"name": name, "key": key, "inputs": inputs, "info": info}, indent=2,
                                            default=str))
    replace_folder(tmp, out_dir)
    return StageResult(name, out_dir, key, False, info)
