"""The scripted human's private link between its two halves: the hands inside LeRobot's process and the fingers
on the keyboard outside it.

A person at a LeRobot station is one mind with two outputs: hands on the teleoperator (inside the recording
process: :mod:`lerobot_prefflow.sim.lerobot_robot.teleop`, which also sees the simulation) and fingers on the
keyboard (outside it: :mod:`lerobot_prefflow.sim.lerobot_robot.keyboard_driver`, which types into LeRobot's terminal
and hears what LeRobot prints).
Nothing in LeRobot connects the two, so the scripted human uses this link: a folder with two append-only JSON-lines
files, one per direction, each line one message with a ``t`` (``time.time()``) stamp.

- ``human.jsonl`` (hands → fingers, written by the teleoperator): what the human sees in the cell and wants,
  e.g. ``{"event": "episode_start", "episode": 0, "seed": 0}``, ``{"want": "correct", "reason": "misaligned"}``,
  ``{"want": "autonomous"}``, ``{"want": "end_demo", "success": true}``, ``{"event": "correction", ...}``.
- ``keyboard.jsonl`` (fingers → hands, written by the driver): what the human heard LeRobot say, e.g.
  ``{"go": 0}`` (recording of demo 0 has begun), ``{"closed": 0}`` (the recorder closed it),
  ``{"phase": "paused"}`` (a DAgger phase transition LeRobot logged).

Files rather than a socket: either side may start first, a test can read the whole conversation afterwards, and a
crash leaves a readable record. Lines are written whole with one ``write`` and flushed; a reader keeps its offset
and only consumes complete lines.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np

HUMAN_FILE = "human.jsonl"
KEYBOARD_FILE = "keyboard.jsonl"


class JsonlWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - kept open for the session
        self._lock = threading.Lock()

    def write(self, **message) -> dict:
        message = {"t": time.time(), **message}
        line = json.dumps(message, default=_jsonable) + "\n"
        with self._lock:
            self._fh.write(line)
            self._fh.flush()
        return message

    def close(self) -> None:
        with self._lock:
            self._fh.close()


class JsonlTail:
    """Incremental reader of a JSON-lines file that another process appends to (it may not exist yet)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._offset = 0
        self._partial = b""

    def read_new(self) -> list[dict]:
        try:
            size = os.path.getsize(self.path)
        except OSError:
            return []
        if size <= self._offset:
            return []
        with open(self.path, "rb") as fh:
            fh.seek(self._offset)
            data = fh.read(size - self._offset)
        self._offset += len(data)
        data = self._partial + data
        *lines, self._partial = data.split(b"\n")
        return [json.loads(line) for line in lines if line.strip()]


def read_all(path: str | Path) -> list[dict]:
    """Every complete message of a link file (for tests and reports)."""
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
