"""Writing results so that an interrupted job never leaves one that looks complete.

Every long job here (datasets, pairs conversions, feature caches, benchmark stages) builds its output in a
temporary sibling of the destination and moves it into place only once it is finished. These are the helpers
they all use.
"""

from __future__ import annotations

import errno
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


def remove_stale_partials(dest: str | Path, tags: tuple[str, ...] = ("partial", "old")) -> list[Path]:
    """Delete the `partial_sibling`s of `dest` left by processes that no longer run (a kill -9 leaves them).

    Siblings of a live process (another run building `dest` right now) are kept. Process ids are per host, so
    this is only right on the machine that made them, like the rest of this module's guarantees."""
    dest = Path(dest)
    removed = []
    for tag in tags:
        for path in dest.parent.glob(f".{dest.name}.{tag}-*"):
            pid = path.name.rsplit("-", 1)[-1]
            if not pid.isdigit() or int(pid) == os.getpid() or _alive(int(pid)):
                continue
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# -- a full disk --------------------------------------------------------------------------------------------------
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class DiskFullError(OSError):
    """No space left (or the quota is used up) where a result was being written; the message names the folder,
    the space that was free and, where known, the space needed."""


def is_disk_full(err: BaseException | None) -> bool:
    """Whether `err`, or an error it was raised from, is "no space left on device" (libraries such as pyarrow,
    PyAV or safetensors re-raise it as their own types, some without an errno)."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, DiskFullError):
            return True
        if isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS:
            return True
        if "No space left on device" in str(err) or "Disk quota exceeded" in str(err):
            return True
        err = err.__cause__ or err.__context__
    return False


def free_bytes(path: str | Path) -> int | None:
    """Free bytes on the filesystem holding `path` (or its nearest existing parent); None if unknown."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def human_bytes(n: int | float | None) -> str:
    if n is None:
        return "?"
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def disk_full_message(path: str | Path, needed: int | None = None, what: str = "the result",
                      detail: str | None = None) -> str:
    free = free_bytes(path)
    need = f"; {what} needs about {human_bytes(needed)}" if needed is not None else ""
    return (f"No space left on the disk holding {path} while writing {what}{f' ({detail})' if detail else ''}: "
            f"{human_bytes(free)} free there{need}. Free some space on it (`df -h {path}`) or write somewhere else.")


def _replace_file(path: Path, write) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)  # a torn temp file would only take space
        if isinstance(err, Exception) and not isinstance(err, DiskFullError) and is_disk_full(err):
            raise DiskFullError(errno.ENOSPC, disk_full_message(path.parent, what=path.name)) from err
        raise


def write_text(path: str | Path, text: str) -> None:
    """Write `text` to `path` atomically: readers see the old file or the new one, never a torn one."""
    _replace_file(Path(path), lambda fh: fh.write(text.encode("utf-8")))


def write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    """`np.savez` to `path` atomically."""
    _replace_file(Path(path), lambda fh: np.savez(fh, **arrays))
