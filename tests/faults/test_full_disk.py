"""A full disk while `prefflow-pairs` converts and while `lerobot-train` saves a scorer checkpoint: a clear error that
names the disk and the space, no output that looks valid, and the interrupted work goes on once space is freed.

The disk is a real one: a small tmpfs mounted for the test (needs root; skipped where `mount` is refused), filled
with a filler file. See docs/reliability.md."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_prefflow.data.testing import write_takeover_dataset
from lerobot_prefflow.scripts import prefflow_pairs

from ..conftest import ACTION_DIM, CAMERAS, STATE_DIM

REPO = Path(__file__).resolve().parents[2]
T, F = True, False
FLAGS = [[F, F, T, T, T, T], [T] * 5]


@contextlib.contextmanager
def tmpfs(where: Path, size: str):
    where.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def fill(disk: Path, leave: int) -> Path:
    """A filler file that leaves `leave` bytes free on `disk`."""
    filler = disk / "filler"
    with open(filler, "wb") as fh:
        fh.write(b"\0" * max(0, shutil.disk_usage(disk).free - leave))
    return filler


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    d = tmp_path_factory.mktemp("full_disk")
    write_takeover_dataset(d / "takeovers", FLAGS, repo_id="local/takeovers", use_videos=False)
    write_pi05_small_checkpoint(d / "base", CAMERAS, STATE_DIM, ACTION_DIM, image_size=32)
    return d


# ------------------------------------------------------------------------------------------------------------------
# prefflow-pairs
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("leave", [0, 20_000], ids=["at-the-lock", "while-writing-the-dataset"])
def test_full_disk_during_conversion_names_the_disk_keeps_the_work_and_resume_finishes(inputs, tmp_path, leave):
    with tmpfs(tmp_path / "disk", "2M") as disk:
        filler = fill(disk, leave)
        out = disk / "pairs"
        argv = ["--takeovers.repo_id=local/takeovers", f"--takeovers.root={inputs / 'takeovers'}",
                f"--policy.path={inputs / 'base'}", "--policy.device=cpu", "--output.repo_id=local/pairs",
                f"--output.root={out}", "--progress=false", "--scored_steps=3"]
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = prefflow_pairs.main(argv)
        message = err.getvalue()
        assert code == 2, message
        assert f"No space left on the disk holding {disk}" in message and f"converting into {out}" in message
        assert "free)" in message and "at most about the size of its inputs" in message and "Traceback" not in message
        assert not out.exists()  # nothing at the output, not even a folder
        work = disk / ".pairs.prefflow-work"
        if leave:  # the episodes' robot chunks were sampled before the disk filled up: kept, and named
            assert sorted(p.name for p in (work / "units").iterdir()) == ["takeover_ep000000.npz",
                                                                           "takeover_ep000001.npz"]
            assert f"Finished episodes are kept in {work}" in message and "--resume=true" in message
            assert not (work / "dataset" / "meta" / "episodes").exists()  # the dataset inside was not finished
        else:  # full from the start: not even the lock file could be written
            assert sorted(p.name for p in disk.iterdir()) == ["filler"]
        assert not any(p.name.endswith(".prefflow-lock") for p in disk.iterdir())

        filler.unlink()
        with contextlib.redirect_stdout(io.StringIO()) as stdout:
            assert prefflow_pairs.main(argv + ["--resume=true"]) == 0
        info = json.loads((out / "meta" / "info.json").read_text())
        assert (info["total_episodes"], info["total_frames"]) == (2, 5)
        sampling = next(line for line in stdout.getvalue().splitlines() if line.startswith("robot-chunk sampling"))
        assert (" 0 windows in" in sampling) == bool(leave), sampling  # resumed: the kept episodes are not redone
        assert sorted(p.name for p in disk.iterdir()) == ["pairs"]


# ------------------------------------------------------------------------------------------------------------------
# lerobot-train: the disk fills up between two checkpoints
# ------------------------------------------------------------------------------------------------------------------
# lerobot-train, with one change: right after the first checkpoint is complete (`last` points at it), the disk is
# filled up to `PF_LEAVE` bytes, as another process on the machine might.
TRAIN_FILLING_THE_DISK = r"""
import os, shutil, sys
from pathlib import Path
import lerobot.scripts.lerobot_train as lt
disk, leave = Path(os.environ["PF_DISK"]), int(os.environ["PF_LEAVE"])
original = lt.update_last_checkpoint
def update_then_fill(checkpoint_dir):
    original(checkpoint_dir)
    if not (disk / "filler").exists():
        with open(disk / "filler", "wb") as fh:
            fh.write(b"\0" * max(0, shutil.disk_usage(disk).free - leave))
lt.update_last_checkpoint = update_then_fill
sys.argv = ["lerobot-train", *sys.argv[1:]]
lt.main()
"""


def test_full_disk_during_a_scorer_checkpoint_names_the_folder_and_last_stays_on_the_complete_one(
        base_dir, pairs_dir, tmp_path):
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    with tmpfs(tmp_path / "disk", "8M") as disk:
        out = disk / "run"
        script = tmp_path / "train_filling_the_disk.py"
        script.write_text(TRAIN_FILLING_THE_DISK)
        cmd = [sys.executable, str(script), "--policy.type=prefflow", f"--policy.base_path={base_dir}",
               "--dataset.repo_id=local/prefflow_pairs_synthetic", f"--dataset.root={pairs_dir}",
               "--policy.device=cpu", "--policy.push_to_hub=false", "--trackio.enable=false", "--num_workers=0",
               f"--output_dir={out}", "--steps=4", "--save_freq=2", "--batch_size=8", "--seed=3"]
        # 100 kB left: the second checkpoint's config.json fits, its model.safetensors (≈ 630 kB) does not
        done = subprocess.run(cmd, env={**env, "PF_DISK": str(disk), "PF_LEAVE": "100000"}, capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 1, done.stderr[-3000:]
        stderr = done.stderr
        second = out / "checkpoints" / "000004" / "pretrained_model"
        assert "DiskFullError" in stderr and f"No space left on the disk holding {second}" in stderr, stderr[-3000:]
        assert "the scorer's model.safetensors needs about" in stderr and "free there" in stderr
        # `last` is still the first checkpoint, which is complete; the second holds nothing loadable
        checkpoints = out / "checkpoints"
        assert os.readlink(checkpoints / "last") == "000002"
        first = checkpoints / "000002"
        assert (first / "training_state" / "training_step.json").is_file()
        assert json.loads((first / "training_state" / "training_step.json").read_text())["step"] == 2
        assert not (second / "config.json").exists() and not (second / "model.safetensors").exists()
        assert not (checkpoints / "000004" / "training_state").exists()

        # `--resume=true` from `last` then goes on as after a kill mid-save (the same leftover: a 000004 folder without
        # a loadable model), which tests/faults/test_kill_resume.py runs to the end: not repeated here (≈ 20 s).
        from safetensors import safe_open

        with safe_open(str(first / "pretrained_model" / "model.safetensors"), framework="pt") as fh:
            assert all(k.startswith("scorer.") for k in fh.keys())
