"""`prefflow-pairs` on damaged input: every fault ends in a clear error that names the file / episode / frame and
the fix, stops before the base is loaded, and leaves nothing at the output that looks like a dataset; and a second
converter on one output refuses while the first finishes. See docs/reliability.md.

The datasets are tiny (2 episodes, 11 frames, 32×32 cameras) and written with LeRobot's own API
(`lerobot_prefflow.data.testing`); each fault is then made on a copy, the way it happens on disk (a cut-short
file, a value overwritten in the parquet, a metadata row without frames)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lerobot_prefflow.data import robot_chunks
from lerobot_prefflow.data.testing import robot_features, write_takeover_dataset
from lerobot_prefflow.data.work import lock_path
from lerobot_prefflow.scripts import prefflow_pairs

from ..conftest import ACTION_DIM, CAMERAS, STATE_DIM

T, F = True, False
FLAGS = [[F, F, T, T, T, T], [T] * 5]  # K=3: windows at frames 2, 3 of episode 0 and 0, 1, 2 of episode 1
K = 3
REPO = Path(__file__).resolve().parents[2]
DATA_FILE = "data/chunk-000/file-000.parquet"
FRONT = "videos/observation.images.front/chunk-000/file-000.mp4"


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    d = tmp_path_factory.mktemp("bad_data")
    write_takeover_dataset(d / "img", FLAGS, repo_id="local/img", use_videos=False)
    write_takeover_dataset(d / "vid", FLAGS, repo_id="local/vid", use_videos=True)
    write_pi05_small_checkpoint(d / "base", CAMERAS, STATE_DIM, ACTION_DIM, image_size=32)
    return d


@pytest.fixture
def no_base(monkeypatch):
    """Fails the test if the converter gets as far as loading the base: bad input must be refused before."""
    def refuse(*args, **kwargs):
        raise AssertionError("the base was loaded: the fault was not caught before sampling")

    monkeypatch.setattr(robot_chunks, "RobotChunkSampler", refuse)


def argv(clean: Path, src: Path, out: Path, *extra: str, base: Path | None = None) -> list[str]:
    return [f"--takeovers.repo_id=local/{src.name}", f"--takeovers.root={src}",
            f"--policy.path={base or clean / 'base'}", "--policy.device=cpu", "--output.repo_id=local/pairs_bad",
            f"--output.root={out}", "--progress=false", f"--scored_steps={K}", *extra]


def convert(clean: Path, src: Path, out: Path, *extra: str, base: Path | None = None) -> tuple[int, str]:
    """The CLI's `main(argv)`, in process: (exit code, stderr)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = prefflow_pairs.main(argv(clean, src, out, *extra, base=base))
    return code, err.getvalue()


def assert_refused(code: int, err: str, out: Path, *needles: str) -> None:
    assert code == 2, err
    for needle in needles:
        assert needle in err, f"{needle!r} not in: {err}"
    assert "Traceback" not in err
    # Nothing that looks like a dataset, no work folder (the refusal came before any sampling), no lock left.
    assert not out.exists() and not (out / "meta" / "info.json").exists()
    assert not (out.parent / f".{out.name}.prefflow-work").exists()
    assert not lock_path(out).exists()


def copy(clean: Path, name: str, tmp_path: Path) -> Path:
    dest = tmp_path / name
    shutil.copytree(clean / name, dest)
    return dest


def edit_column(root: Path, key: str, values, typ) -> None:
    """Overwrite one column of the data file in place (as a buggy recorder or a bad edit would)."""
    path = root / DATA_FILE
    table = pq.read_table(path)
    column = pa.array(values, type=typ)
    table = table.set_column(table.schema.get_field_index(key), pa.field(key, column.type), column)
    pq.write_table(table, path)


def edit_feature(root: Path, key: str, **fields) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    info["features"][key].update(fields)
    path.write_text(json.dumps(info, indent=4))


# ------------------------------------------------------------------------------------------------------------------
# Data files and metadata
# ------------------------------------------------------------------------------------------------------------------
def test_truncated_parquet_names_the_file_its_episodes_and_the_fix(clean, tmp_path, no_base):
    src = copy(clean, "img", tmp_path)
    path = src / DATA_FILE
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # an interrupted copy
    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", DATA_FILE, "is damaged", "episode(s) [0,1]",
                   "copy it again from the recording")


def test_zero_length_episode_is_refused_with_the_episodes_to_convert(clean, tmp_path, no_base, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # LeRobot does not write an empty episode ...
    ds = LeRobotDataset.create("local/empty", 30, robot_features(CAMERAS, 32, STATE_DIM, ACTION_DIM, False),
                               root=tmp_path / "empty", use_videos=False)
    with pytest.raises(ValueError, match="add_frame"):
        ds.save_episode()
    # ... so the metadata says one: a third episode of length 0 (a recording that died before its first frame).
    src = copy(clean, "img", tmp_path)
    meta = next((src / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(meta)
    rows = table.to_pylist()
    rows.append({**rows[-1], "episode_index": 2, "length": 0, "dataset_from_index": rows[-1]["dataset_to_index"]})
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), meta)
    info = json.loads((src / "meta" / "info.json").read_text())
    info.update(total_episodes=3, splits={"train": "0:3"})
    (src / "meta" / "info.json").write_text(json.dumps(info, indent=4))

    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", "episode(s) [2] have 0 frames", "--takeovers.episodes=[0,1]")
    # The fix it names works: the other episodes convert.
    monkeypatch.undo()
    code, err = convert(clean, src, tmp_path / "out", "--takeovers.episodes=[0,1]")
    assert code == 0, err
    assert json.loads((tmp_path / "out" / "meta" / "info.json").read_text())["total_frames"] == 5


# ------------------------------------------------------------------------------------------------------------------
# Values: NaN / inf in action and observation.state
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key,value", [("action", np.nan), ("action", np.inf), ("observation.state", np.nan),
                                       ("observation.state", -np.inf)])
def test_non_finite_action_or_state_names_episode_frame_and_the_episodes_to_keep(clean, tmp_path, no_base, key,
                                                                                 value):
    src = copy(clean, "img", tmp_path)
    rows = pq.read_table(src / DATA_FILE).column(key).to_pylist()
    rows[6 + 2][1] = float(value)  # episode 1 (rows 6..10), frame 2, dim 1: inside the windows of episode 1
    edit_column(src, key, rows, pa.list_(pa.float32(), len(rows[0])))
    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", f"episode 1 frame 2: `{key}`[1] = {value:g} (not finite",
                   "--takeovers.episodes=[0]")


def test_the_fix_named_for_a_bad_episode_converts_the_others(clean, tmp_path):
    src = copy(clean, "img", tmp_path)
    rows = pq.read_table(src / DATA_FILE).column("action").to_pylist()
    rows[8][1] = float("nan")
    edit_column(src, "action", rows, pa.list_(pa.float32(), ACTION_DIM))
    code, err = convert(clean, src, tmp_path / "out", "--takeovers.episodes=[0]")
    assert code == 0, err
    info = json.loads((tmp_path / "out" / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (1, 2)  # episode 0's two windows


# ------------------------------------------------------------------------------------------------------------------
# The takeover flag: another dtype, other values, another shape
# ------------------------------------------------------------------------------------------------------------------
def flags_of(src: Path) -> list[bool]:
    return pq.read_table(src / DATA_FILE).column("intervention").to_pylist()


def test_flag_as_strings_is_refused(clean, tmp_path, no_base):
    src = copy(clean, "img", tmp_path)
    edit_column(src, "intervention", ["yes" if f else "no" for f in flags_of(src)], pa.string())
    edit_feature(src, "intervention", dtype="string")
    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", "`intervention` as string of shape (1,)", "no takeover flag",
                   "--takeovers.intervention_key=<column>")


def test_flag_as_floats_other_than_0_1_names_episode_and_frame(clean, tmp_path, no_base):
    # float32 0/1 is HIL-SERL's flag and converts (tests/test_pairs_convert.py::test_hil_serl_dataset); 0.3 is no
    # flag (before, it was read as "no takeover" and the run ended in a misleading "no complete window").
    src = copy(clean, "img", tmp_path)
    edit_column(src, "intervention", [0.3 if f else 0.0 for f in flags_of(src)], pa.float32())
    edit_feature(src, "intervention", dtype="float32")
    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", "episode 0 frame 2: `intervention`[0] = 0.3 (not 0/1",
                   "episode 1 frame 0", "--takeovers.intervention_key=<column>")


def test_flag_of_another_shape_is_refused(clean, tmp_path, no_base):
    # Before, the first of the two values was used silently.
    src = copy(clean, "img", tmp_path)
    edit_column(src, "intervention", [[f, not f] for f in flags_of(src)], pa.list_(pa.bool_(), 2))
    edit_feature(src, "intervention", shape=[2])
    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", "`intervention` as bool of shape (2,)", "no takeover flag",
                   "--takeovers.intervention_key=<column>")


# ------------------------------------------------------------------------------------------------------------------
# Videos: missing, corrupt, cut short
# ------------------------------------------------------------------------------------------------------------------
def test_missing_video_file_names_the_file_camera_and_episodes(clean, tmp_path, no_base):
    src = copy(clean, "vid", tmp_path)
    (src / FRONT).unlink()
    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", FRONT, "is missing", "camera `observation.images.front`",
                   "episode(s) [0,1]", "Copy it from the recording")
    assert "huggingface.co" not in err  # before: LeRobot's fallback download, refused offline, was all it said


@pytest.mark.parametrize("damage", ["junk", "cut_short"])
def test_corrupt_video_names_episode_frame_camera_and_file_before_sampling(clean, tmp_path, no_base, damage):
    src = copy(clean, "vid", tmp_path)
    path = src / FRONT
    data = path.read_bytes()
    if damage == "junk":  # same size, garbage content
        path.write_bytes(np.random.default_rng(0).bytes(len(data)))
        where = "frame 2 of episode 0"  # the first frame the conversion reads
    else:  # header intact (LeRobot writes the moov atom first), the end missing: episode 1's frames
        path.write_bytes(data[: int(len(data) * 0.6)])
        where = "frame 0 of episode 1"
    code, err = convert(clean, src, tmp_path / "out")
    assert_refused(code, err, tmp_path / "out", where, "camera `observation.images.front`", FRONT,
                   "copy it again from the recording")
    assert "observation.images.wrist" not in err  # the intact camera is not blamed


def test_missing_base_is_refused_before_anything_is_written(clean, tmp_path):
    nowhere = tmp_path / "nowhere" / "pretrained_model"
    code, err = convert(clean, clean / "img", tmp_path / "out", base=nowhere)
    assert_refused(code, err, tmp_path / "out", str(nowhere), "does not exist")


# ------------------------------------------------------------------------------------------------------------------
# Two converters on one output
# ------------------------------------------------------------------------------------------------------------------
def test_second_converter_on_one_output_refuses_and_the_first_finishes(clean, tmp_path):
    out = tmp_path / "out"
    lock = lock_path(out)
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    log = tmp_path / "first.log"
    with open(log, "w") as fh:
        first = subprocess.Popen([sys.executable, "-m", "lerobot_prefflow.scripts.prefflow_pairs",
                                  *argv(clean, clean / "img", out)], cwd=REPO, env=env, stdout=fh, stderr=fh)
    try:
        deadline = time.monotonic() + 240
        while not (lock.is_file() and lock.read_text().startswith(f"pid {first.pid} ")):
            assert first.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, "the first converter never took the lock"
            time.sleep(0.02)
        code, err = convert(clean, clean / "img", out)
        still_running = first.poll() is None
        rc = first.wait(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert still_running  # the refusal happened while the first held the output
    assert code == 2 and "Another prefflow-pairs" in err and str(lock) in err and f"pid {first.pid}" in err, err
    assert rc == 0, log.read_text()[-3000:]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (2, 5)
    assert not lock.exists() and not (tmp_path / ".out.prefflow-work").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["first.log", "out"]  # the second left nothing
