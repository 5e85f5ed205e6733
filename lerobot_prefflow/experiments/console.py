"""What `prefflow-bench` prints: one line per task and stage kind on the terminal, everything else in log files.

Each stage's own output (LeRobot's logs, the video encoders' banners, progress bars, warnings) goes to
`<stage folder>/stage.log`, at the level of file descriptors, so that C libraries writing to stderr are caught
too. The terminal gets a line such as

    usb       scorers       8 built              2m14s   run 5m02s, ETA ~3 min

rewritten in place while the stages of that kind run (when the terminal is a TTY and one task is built at a time)
and ended when the next kind begins. `--verbose` keeps the old behaviour: every log line on the terminal.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

# Stage names (`<kind>:<task>:...`, see pipeline.py) grouped as the README and `--stage` name them.
STAGE_GROUPS = {"demos": "demos", "base": "base", "deployed_base": "base", "takeovers": "takeovers",
                "pairs": "pairs", "scorer": "scorers", "bc": "baselines", "rollouts": "baselines",
                "qgf": "baselines", "eval": "evaluations"}


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


@contextlib.contextmanager
def output_to(log_file: Path) -> Iterator[None]:
    """Send everything this process writes to stdout and stderr (Python and C alike) to `log_file`."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(log_file, "a") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


class Console:
    """The terminal side of a benchmark run (see the module docstring)."""

    def __init__(self, expected_minutes: float | None = None, in_place: bool | None = None):
        # A handle on the terminal that survives `output_to` pointing fds 1 and 2 at a log file.
        self.terminal = os.fdopen(os.dup(1), "w", buffering=1)
        self.in_place = self.terminal.isatty() if in_place is None else in_place
        self.expected = 60 * expected_minutes if expected_minutes else None
        self.started = time.monotonic()
        self._group: tuple[str, str] | None = None
        self._counts = {"built": 0, "cached": 0}
        self._seconds = 0.0
        self._line = ""

    def print(self, text: str = "") -> None:
        self._end_line()
        self.terminal.write(text + "\n")

    def stage(self, name: str, seconds: float, cached: bool) -> None:
        """Count a finished stage into its task's line for its kind."""
        kind, _, rest = name.partition(":")
        task = rest.split(":")[0]
        group = (task, STAGE_GROUPS.get(kind.split("_w")[0], kind))
        if group != self._group:
            self._end_line()
            self._group, self._counts, self._seconds = group, {"built": 0, "cached": 0}, 0.0
        self._counts["cached" if cached else "built"] += 1
        self._seconds += 0.0 if cached else seconds
        self._line = self._format()
        if self.in_place:
            self.terminal.write("\r" + self._line)

    def finish(self) -> None:
        """End the line in progress (before printing anything else)."""
        self._end_line()

    def _format(self) -> str:
        task, group = self._group
        counts = ", ".join(f"{n} {what}" for what, n in self._counts.items() if n)
        run = time.monotonic() - self.started
        eta = f", ETA ~{max(1, round((self.expected - run) / 60))} min" if self.expected and run < self.expected \
            else ""
        return f"  {task:<9} {group:<12} {counts:<20} {_duration(self._seconds):>7}   run {_duration(run)}{eta}"

    def _end_line(self) -> None:
        if self._line:
            self.terminal.write(("\r" if self.in_place else "") + self._line + "\n")
            self._line = ""
