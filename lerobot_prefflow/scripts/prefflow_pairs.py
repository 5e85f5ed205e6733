"""`prefflow-pairs`: convert takeover recordings (+ expert demos) into a pairs dataset; see `data/convert.py`.

Run it as `prefflow-pairs ...`, or sharded: `accelerate launch [--cpu] --num_processes N -m
lerobot_prefflow.scripts.prefflow_pairs ...`.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from ..atomic import free_bytes, human_bytes, is_disk_full
from ..data.convert import run
from ..data.pairs_config import PairsConfig, PairsError, output_paths
from ..unfinalized import unfinalized_recording, unsaved_episodes


def parse_args(argv: Sequence[str] | None = None) -> PairsConfig:
    import draccus

    return draccus.parse(config_class=PairsConfig, args=list(sys.argv[1:] if argv is None else argv))


def _folder_bytes(path) -> int:
    path = Path(path)
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0


def disk_full_message(cfg: PairsConfig, err: BaseException) -> str:
    """What a full disk means for a conversion: where, how much is free, about how much it needs, and the fix."""
    root, work = output_paths(cfg)
    inputs = [Path(r).expanduser() for r in (cfg.takeovers.root, cfg.demos.root if cfg.demos.repo_id else None)
              if r]
    needed = sum(_folder_bytes(r) for r in inputs)
    estimate = (f" The pairs dataset takes at most about the size of its inputs ({human_bytes(needed)}; more if it "
                "stores images where the inputs have videos) and is built on the same disk, in the work folder, "
                "before it is moved into place." if needed else "")
    kept = (f" Finished episodes are kept in {work} ({human_bytes(_folder_bytes(work))}): free space and rerun with "
            "`--resume=true` to go on from them, or `--overwrite=true` to start over elsewhere."
            if work.is_dir() else " Free space and rerun.")
    return (f"No space left on the disk holding {root.parent} ({human_bytes(free_bytes(root.parent))} free) while "
            f"converting into {root}: {type(err).__name__}: {err}.{estimate} The output is moved to {root} only once "
            f"it is complete, so nothing there is half written.{kept}")


def check_recordings(cfg: PairsConfig) -> str | None:
    """Local inputs that a recorder left unfinished: a recording killed before LeRobot finalized it is refused,
    named as such (sources.py would call its data file damaged); episodes recorded but never saved are noted."""
    for source, option in ((cfg.takeovers, "--takeovers"), (cfg.demos, "--demos")):
        if not (source.repo_id and source.root):
            continue
        what = f"{option[2:-1]} dataset `{source.repo_id}`"
        reason = unfinalized_recording(source.root, what, option)
        if reason:
            return reason
        unsaved = unsaved_episodes(source.root)
        if unsaved:
            print(f"prefflow-pairs: note: in the {what}, the frames of episode(s) {unsaved} were recorded but never "
                  f"saved (the recorder stopped before `save_episode`; they lie in {source.root}/images/): they are "
                  "not part of the dataset, so they are skipped; its saved episodes are converted.", file=sys.stderr)
    return None


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse_args(argv)  # before the imports below, so that --help is quick
    from ..base import BaseResolutionError
    from ..data.robot_chunks import IncompatibleBaseError

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    refusal = check_recordings(cfg)
    if refusal:
        print(f"prefflow-pairs: error: {refusal}", file=sys.stderr)
        return 2
    try:
        run(cfg)
    except (PairsError, IncompatibleBaseError, BaseResolutionError) as err:
        print(f"prefflow-pairs: error: {err}", file=sys.stderr)
        return 2
    except Exception as err:
        if not is_disk_full(err):
            raise
        print(f"prefflow-pairs: error: {disk_full_message(cfg, err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
