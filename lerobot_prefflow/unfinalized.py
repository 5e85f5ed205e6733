"""Recognising a LeRobot recording that was stopped before `finalize()` (kill -9, a crash, power loss).

LeRobot 0.7's recorder (`LeRobotDataset.create` … `add_frame` / `save_episode` … `finalize`, as lerobot-record and
lerobot-rollout use it) keeps the data file's Parquet writer and the episode metadata open until `finalize()`: a
saved episode's rows are in `data/…/file-*.parquet`, but the file's footer (which says where they are) and
`meta/episodes/` are only written at the end. A recording that never got there cannot be opened at all, not even
its saved episodes. Ctrl-C lets lerobot-record / lerobot-rollout finalize; SIGKILL cannot be caught. This names
that case, instead of calling the data file damaged and suggesting to copy it again
(tests/faults/test_takeover_recording_killed.py).
"""

from __future__ import annotations

import json
from pathlib import Path

PARQUET_MAGIC = b"PAR1"


def _has_parquet_footer(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            if fh.tell() < 12:
                return False
            fh.seek(-4, 2)
            return fh.read(4) == PARQUET_MAGIC
    except OSError:
        return False


def _episodes(indices) -> str:
    indices = list(indices)
    if len(indices) > 6:
        return f"[{indices[0]}, …, {indices[-1]}]"
    return "[" + ",".join(map(str, indices)) + "]"


def unsaved_episodes(root: str | Path) -> list[int]:
    """Episodes whose frames a recorder added but never saved (`images/<camera>/episode-<n>/` with n at or past
    `total_episodes`; LeRobot deletes the folder once the episode is saved and encoded): not in the dataset,
    whether or not it was finalized."""
    root = Path(root).expanduser()
    try:
        saved = int(json.loads((root / "meta" / "info.json").read_text()).get("total_episodes") or 0)
    except (OSError, ValueError):
        return []
    return sorted({int(d.name.split("-")[-1]) for d in (root / "images").glob("*/episode-*")
                   if d.is_dir() and d.name.split("-")[-1].isdigit() and int(d.name.split("-")[-1]) >= saved})


def unfinalized_recording(root: str | Path, what: str = "dataset", option: str = "--takeovers") -> str | None:
    """Why the local dataset at `root` is a recording stopped before LeRobot finalized it, or None."""
    root = Path(root).expanduser()
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
    except (OSError, ValueError):
        return None
    saved = int(info.get("total_episodes") or 0)
    data_files = sorted((root / "data").glob("*/*.parquet"))
    meta_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    open_data = [p for p in data_files if not _has_parquet_footer(p)]
    open_meta = [p for p in meta_files if not _has_parquet_footer(p)]
    # Unfinalized: no episode index at all, or an index file still open as well as a data file (past 10 episodes
    # LeRobot flushes the index into a file it closes only at the end). A data file alone without its footer, beside
    # a complete index, is a file cut short later (a copy, a download): sources.py names that one.
    if saved == 0 or (meta_files and not (open_meta and open_data)):
        return None
    open_files = open_data + open_meta
    unsaved = unsaved_episodes(root)
    signs = []
    if not meta_files:
        signs.append("meta/episodes/ was never written")
    if open_files:
        signs.append(f"{', '.join(p.relative_to(root).as_posix() for p in open_files)} "
                     f"{'has' if len(open_files) == 1 else 'have'} no Parquet footer")
    if unsaved:
        signs.append(f"the frames of episode(s) {_episodes(unsaved)} were recorded but never saved "
                     f"(images/<camera>/episode-…)")
    return (
        f"The {what} at {root} is a recording that was stopped before LeRobot finalized it ({'; '.join(signs)}): "
        "the recorder was killed (SIGKILL), crashed or lost power. LeRobot 0.7 writes the data file's footer and "
        "the episode index (meta/episodes) only when a recording is finalized, so none of its episodes can be "
        f"read, not even the {saved} it had saved ({_episodes(range(saved))}), and there is nothing to convert: "
        f"`{option}.episodes=[…]` cannot leave the unfinished one out. Record the episodes again. To stop a "
        "recording early, press Ctrl-C: lerobot-record and lerobot-rollout then finalize the dataset and keep its "
        "saved episodes (a kill -9 cannot be caught, and lerobot-record does not catch SIGTERM either)."
    )
