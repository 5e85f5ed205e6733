"""The committed command that makes a shipped base (see `shipped_base.py`):

    python -m lerobot_prefflow.experiments.ship_base --preset=main --task=usb --workdir=outputs/bench/main

builds that preset's base stage for the task (or reads it from its cache: a finished `prefflow-bench --preset=main`
run's workdir) and copies its checkpoint into the package with its provenance: the commands, git commit, preset
settings, seed, data sizes, final training loss and the sha256 fingerprint the quick benchmark checks.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import shutil
import sys
from pathlib import Path

from lerobot_prefflow.atomic import replace_folder
from lerobot_prefflow.package_data import PACKAGE_ROOT
from lerobot_prefflow.sim import SIM_VERSION

from .pipeline import BASE_CONFIG, Benchmark, _last_metrics
from .presets import PRESETS, Preset
from .report import code_version
from .shipped_base import PROVENANCE, SHIPPED_ROOT, fingerprint
from .stages import STAGE_FILE, stage_key


def _git_commit() -> dict:
    """The commit the base was shipped from; changes to the package's code (the shipped bases aside) mean the commit
    alone does not reproduce the base."""
    return code_version(exclude=("shipped_bases",))


def _without_paths(argv: list[str]) -> list[str]:
    """The command's arguments with this machine's paths replaced by what they stand for (provenance is shared)."""
    out, placeholder = [], {"--workdir": "<workdir>", "--root": "<root>"}
    skip = False
    for arg in argv:
        if skip:
            skip = False
            continue
        flag = arg.split("=", 1)[0]
        if flag in placeholder:
            out.append(f"{flag}={placeholder[flag]}")
            skip = "=" not in arg  # `--workdir DIR`: drop DIR too
        else:
            out.append(arg)
    return out


class CachedStagesOnly(Benchmark):
    """A benchmark that reads finished stages and refuses to build any (nor to touch a run's `.partial` folders)."""

    def _stage(self, name: str, path: Path, inputs: dict, build):
        marker = Path(path) / STAGE_FILE
        if not marker.is_file() or json.loads(marker.read_text()).get("key") != stage_key(inputs):
            raise FileNotFoundError(f"--no-build: {path} holds no finished {name} stage with these inputs; let its "
                                    "prefflow-bench run finish, or drop --no-build to build it here.")
        return super()._stage(name, path, inputs, build)


def ship(preset: Preset, task: str, workdir: Path, root: Path = SHIPPED_ROOT, argv: list[str] | None = None,
         build: bool = True) -> Path:
    """Build (or read from its cache) `preset`'s base stage for `task` in `workdir` and copy it into `root`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    preset_name = preset.name
    if preset.shipped_base:
        raise ValueError(f"--preset={preset_name} loads a shipped base rather than training one: ship the base of a "
                         "preset that trains its own (main or paper).")
    preset = Preset(**{**preset.to_dict(), "tasks": (task,)})
    bench = (Benchmark if build else CachedStagesOnly)(preset, workdir)
    demos = bench.demos(task)
    base = bench.base(task, demos)
    model = (base.path / "model").resolve()
    meta = LeRobotDatasetMetadata(f"local/demos_{task}", root=demos.path / "dataset")
    stage = json.loads((base.path / "stage.json").read_text())
    commit = _git_commit()
    tmp = Path(root) / f".{task}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for path in sorted(model.iterdir()):
        if path.is_dir():
            raise ValueError(f"{model} holds a folder ({path.name}/): a shipped base is flat files only (the "
                             "fingerprint covers files); save its processors without artifacts.")
        shutil.copy(path, tmp / path.name)
    record = {
        "task": task,
        "command": f"prefflow-bench --preset={preset_name} --tasks={task} --stage=base --workdir=<workdir>",
        "ship_command": "python -m lerobot_prefflow.experiments.ship_base "
                        + " ".join(shlex.quote(a) for a in _without_paths(argv if argv is not None else sys.argv[1:])),
        **commit, "sim_version": SIM_VERSION, "preset": preset_name, "seed": preset.training_seeds[0],
        "base_config": json.loads(BASE_CONFIG.read_text()),
        "training": {"steps": preset.base_steps, "batch_size": preset.base_batch,
                     "seconds": stage["info"].get("seconds"),
                     "final_metrics": _last_metrics(base.path / "train_base.log")},
        "data": {"demos": meta.total_episodes, "frames": meta.total_frames, "image_size": preset.image_size,
                 "episode_length": preset.episode_length, "demos_stage_key": demos.key},
        "base_stage_key": base.key,
        "files": {p.name: p.stat().st_size for p in sorted(tmp.iterdir())},
        "sha256": fingerprint(tmp),
    }
    (tmp / PROVENANCE).write_text(json.dumps(record, indent=2) + "\n")
    return replace_folder(tmp, Path(root) / task)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="main", choices=sorted(PRESETS), help="the preset whose base is shipped (default: main)")
    parser.add_argument("--task", default="usb")
    parser.add_argument("--workdir", type=Path, default=Path("outputs/bench/main"),
                        help="that preset's prefflow-bench workdir (its base stage is built there if missing)")
    parser.add_argument("--no-build", action="store_true",
                        help="only read the workdir's finished stages (fail rather than train a base)")
    parser.add_argument("--root", type=Path, default=SHIPPED_ROOT, help="where shipped bases go (the package's)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    folder = ship(PRESETS[args.preset], args.task, args.workdir.resolve(), args.root, argv,
                  build=not args.no_build)
    record = json.loads((folder / PROVENANCE).read_text())
    print(f"shipped {folder} ({sum(record['files'].values()) / 1e6:.1f} MB, sha256 {record['sha256'][:16]}…)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
