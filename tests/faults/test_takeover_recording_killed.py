"""A takeover recording stopped in the middle of its third episode (two saved, the third's frames added but never
`save_episode`d), then handed to `prefflow-pairs`.

The recorder is LeRobot 0.7's own (`LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize`, as
lerobot-record and `lerobot-rollout --strategy.type=dagger` use it), in a child process:

* killed with SIGKILL: LeRobot writes the data file's Parquet footer and `meta/episodes` only in `finalize()`, so
  even the two saved episodes cannot be read. prefflow-pairs says so (not "the file is damaged, copy it again"),
  names the saved and the unsaved episodes, and writes nothing;
* stopped with Ctrl-C (SIGINT), which lerobot-record turns into `finalize()` (its `finally`): the two saved
  episodes convert, and prefflow-pairs notes the third, recorded but never saved, as skipped.

The sim's recorder (`rollout/dataset.atomic_dataset`, used by `prefflow-sim takeovers`) builds in a hidden sibling
and moves the dataset into place only after `finalize()`: killed, it leaves no dataset, and the next recording
removes the dead one's folder. See docs/reliability.md."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from lerobot_prefflow.data import robot_chunks
from lerobot_prefflow.scripts import prefflow_pairs

from ..conftest import ACTION_DIM, CAMERAS, STATE_DIM

REPO = Path(__file__).resolve().parents[2]
LENGTHS = [6, 6, 6]  # the third is never saved
FLAGS = [False, False, True, True, True, True]  # a 4-frame takeover at the end of each episode

# Records the takeover recording at argv[1] with LeRobot's recorder up to the third episode's frames (saved
# episodes 0 and 1), finalizing it in a `finally` as lerobot-record does; with PF_SIM_ROOT, then records the same
# with the sim's recorder (`atomic_dataset`) at that root; writes the marker and waits to be stopped.
RECORD_THEN_STOP = r"""
import contextlib, os, signal, sys, time
# A child started from a background job inherits SIGINT as ignored (POSIX), and Python then installs no
# KeyboardInterrupt handler: restore it, as a terminal's Ctrl-C would find it.
signal.signal(signal.SIGINT, signal.default_int_handler)
from pathlib import Path
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot_prefflow.data.testing import robot_features
root, marker, sim_root = Path(sys.argv[1]), Path(os.environ["PF_MARKER"]), os.environ.get("PF_SIM_ROOT")
lengths, flags = [6, 6, 6], [False, False, True, True, True, True]
cameras = ["observation.images.wrist", "observation.images.front"]
feats = robot_features(cameras, 32, 10, 4, use_videos=False)  # images: the same files and footers, no encoder
feats["intervention"] = {"dtype": "bool", "shape": (1,), "names": None}

def record(ds):
    rng = np.random.default_rng(0)
    for e, n in enumerate(lengths):
        for f in range(n):
            frame = {c: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for c in cameras}
            frame["observation.state"] = rng.uniform(-1, 1, 10).astype(np.float32)
            frame["action"] = (e + f / 1000 + np.arange(4) / 10).astype(np.float32)
            frame["task"] = "insert the usb connector into the port"
            frame["intervention"] = np.array([flags[f]], dtype=bool)
            ds.add_frame(frame)
        if e < len(lengths) - 1:
            ds.save_episode()  # the third episode's frames are added, never saved

ds = LeRobotDataset.create("local/rollout", 30, feats, root=root, robot_type="so101_follower", use_videos=False)
try:
    record(ds)
    with contextlib.ExitStack() as stack:
        if sim_root:  # prefflow-sim's recorder, killed inside its `with`
            from lerobot_prefflow.rollout.dataset import atomic_dataset
            record(stack.enter_context(atomic_dataset(sim_root, "local/sim_takeovers", feats)))
        marker.write_text(str(os.getpid()))
        time.sleep(600)
finally:
    ds.finalize()
"""


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Path:
    """The recording stopped by SIGKILL (LeRobot's recorder at `killed`, the sim's at `sim_killed`, one process)
    and by SIGINT (`interrupted`); the two children run side by side."""
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    d = tmp_path_factory.mktemp("killed_recording")
    script = d / "record_then_stop.py"
    script.write_text(RECORD_THEN_STOP)
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    runs = {"killed": ({"PF_SIM_ROOT": str(d / "sim_killed")}, signal.SIGKILL), "interrupted": ({}, signal.SIGINT)}
    procs = {}
    for name, (extra, _) in runs.items():
        log = open(d / f"{name}.log", "w")  # noqa: SIM115  (closed below)
        procs[name] = (subprocess.Popen([sys.executable, str(script), str(d / name)], stdout=log, stderr=log,
                                        env={**env, **extra, "PF_MARKER": str(d / f"{name}.marker")}), log)
    write_pi05_small_checkpoint(d / "base", CAMERAS, STATE_DIM, ACTION_DIM, image_size=32)
    try:
        deadline = time.monotonic() + 300
        for name, (proc, log) in procs.items():
            while not (d / f"{name}.marker").is_file():
                assert proc.poll() is None, (d / f"{name}.log").read_text()[-3000:]
                assert time.monotonic() < deadline
                time.sleep(0.05)
            os.kill(proc.pid, runs[name][1])
        for name, (proc, log) in procs.items():
            rc = proc.wait(timeout=120)
            # an uncaught KeyboardInterrupt ends Python by SIGINT too (after the `finally`)
            assert rc == -runs[name][1], (name, rc, (d / f"{name}.log").read_text()[-2000:])
            (d / f"{name}.pid").write_text(str(proc.pid))
    finally:
        for proc, log in procs.values():
            if proc.poll() is None:
                proc.kill()
            log.close()
    return d


@pytest.fixture
def no_base(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the base was loaded")

    monkeypatch.setattr(robot_chunks, "RobotChunkSampler", refuse)


def convert(recordings: Path, name: str, out: Path) -> tuple[int, str]:
    argv = [f"--takeovers.repo_id=local/{name}", f"--takeovers.root={recordings / name}",
            f"--policy.path={recordings / 'base'}", "--policy.device=cpu", "--output.repo_id=local/pairs_out",
            f"--output.root={out}", "--progress=false", "--scored_steps=3"]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = prefflow_pairs.main(argv)
    return code, err.getvalue()


def test_what_a_killed_lerobot_recording_leaves(recordings):
    root = recordings / "killed"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (2, 12)  # info.json counts the saved episodes …
    assert not (root / "meta" / "episodes").exists()  # … but their index was never written
    with pytest.raises(Exception, match="magic bytes not found in footer"):  # nor the data file's footer
        pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    assert sorted(p.name for p in (root / "images" / CAMERAS[0]).iterdir()) == ["episode-000002"]
    assert (root / "data" / "chunk-000" / "file-000.parquet").stat().st_size > 10_000  # the rows are there


def test_prefflow_pairs_names_a_killed_recording_and_its_lost_episodes(recordings, tmp_path, no_base):
    out = tmp_path / "out"
    code, err = convert(recordings, "killed", out)
    assert code == 2, err
    for needle in ("is a recording that was stopped before LeRobot finalized it", "meta/episodes/ was never written",
                   "data/chunk-000/file-000.parquet has no Parquet footer",
                   "the frames of episode(s) [2] were recorded but never saved",
                   "not even the 2 it had saved ([0,1])", "Record the episodes again", "Ctrl-C"):
        assert needle in err, f"{needle!r} not in {err}"
    assert "copy it again" not in err and "Traceback" not in err  # before: "the data file … is damaged … copy it"
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no output, no work folder, no lock


def test_an_interrupted_recording_converts_its_saved_episodes_and_names_the_unsaved_one(recordings, tmp_path):
    root = recordings / "interrupted"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (2, 12)  # finalized: the two saved episodes
    out = tmp_path / "out"
    code, err = convert(recordings, "interrupted", out)
    assert code == 0, err
    assert "note: in the takeover dataset `local/interrupted`, the frames of episode(s) [2] were recorded but never " \
           "saved" in err and "skipped; its saved episodes are converted" in err
    pairs = json.loads((out / "meta" / "prefflow_pairs.json").read_text())
    assert [u[0] for u in pairs["plan"]["units"]] == [0, 1]  # both saved episodes, their windows
    info = json.loads((out / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (2, 4)  # 2 windows of K=3 in each 4-frame takeover


def test_the_sims_recorder_killed_leaves_no_dataset_and_the_next_run_clears_it(recordings, tmp_path):
    root = recordings / "sim_killed"
    pid = (recordings / "killed.pid").read_text()
    assert not root.exists()
    partial = recordings / f".sim_killed.partial-{pid}"
    assert partial.is_dir() and (partial / "meta" / "info.json").is_file()  # hidden, and named as unfinished
    from lerobot_prefflow.data.testing import robot_features
    from lerobot_prefflow.rollout.dataset import atomic_dataset

    import numpy as np

    feats = robot_features(CAMERAS, 32, STATE_DIM, ACTION_DIM, False)
    with atomic_dataset(root, "local/sim_again", feats) as ds:
        assert not partial.exists()  # the dead recorder's folder is gone
        for _ in range(2):
            frame = {cam: np.zeros((32, 32, 3), dtype=np.uint8) for cam in CAMERAS}
            frame.update({"observation.state": np.zeros(STATE_DIM, np.float32),
                          "action": np.zeros(ACTION_DIM, np.float32), "task": "t"})
            ds.add_frame(frame)
        ds.save_episode()
    assert (root / "meta" / "info.json").is_file()
    assert [p.name for p in recordings.iterdir() if p.name.startswith(".sim_killed.")] == []
