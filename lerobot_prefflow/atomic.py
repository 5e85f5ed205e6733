"""Writing results so that an interrupted job never leaves one that looks complete.

Every long job here (datasets, pairs conversions, feature caches, benchmark stages) builds its output in a
temporary sibling of the destination and moves it into place only once it is finished. These are the helpers
they all use.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np


def partial_sibling(dest: str | Path, tag: str = "partial") -> Path:
    """A hidden sibling of `dest` to build it in (same filesystem, so the final move is a rename)."""
    dest = Path(dest)
    return dest.parent / f".{dest.name}.{tag}-{os.getpid()}"


def replace_folder(src: str | Path, dest: str | Path) -> Path:
    """Move the finished folder `src` onto `dest`.

    An existing `dest` is renamed aside first and deleted only after `src` took its place, so at every instant
    `dest` is either the old complete folder or the new one (never a mix, never half-deleted).
    """
    src, dest = Path(src), Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists() or dest.is_symlink():
        trash = partial_sibling(dest, "old")
        dest.rename(trash)
        src.rename(dest)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        src.rename(dest)
    return dest


def _replace_file(path: Path, write) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_text(path: str | Path, text: str) -> None:
    """Write `text` to `path` atomically: readers see the old file or the new one, never a torn one."""
    _replace_file(Path(path), lambda fh: fh.write(text.encode("utf-8")))


def write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    """`np.savez` to `path` atomically."""
    _replace_file(Path(path), lambda fh: np.savez(fh, **arrays))
