"""`kill -9` of the robot-side jobs at their worst moments: what each leaves on disk, and that the rerun (or
`--resume=true`) finishes with the result an uninterrupted run gives.

* `lerobot-train --policy.type=prefflow`, killed while it writes its second checkpoint's weights;
* `prefflow-push --dry_run DIR`, killed while it stages;
* a `prefflow-bench` stage (`experiments/stages.run_stage`), killed inside its build and after it.

Each kill is a real SIGKILL of a child process, sent by this test once the child has reached the moment (it writes
a marker file there and waits). See docs/reliability.md."""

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

import pytest
import torch
from safetensors.torch import load_file

from lerobot_prefflow.scripts import prefflow_push

REPO = Path(__file__).resolve().parents[2]
PAIRS_REPO = "local/prefflow_pairs_synthetic"


def child_env(**extra: str) -> dict:
    return dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1",
                PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]), **extra)


def wait_for(marker: Path, proc: subprocess.Popen, log: Path, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while not marker.is_file():
        assert proc.poll() is None, f"the child ended (rc {proc.returncode}) before the kill point:\n" + \
            log.read_text()[-3000:]
        assert time.monotonic() < deadline, "the child never reached the kill point"
        time.sleep(0.05)


def kill9(proc: subprocess.Popen) -> int:
    os.kill(proc.pid, signal.SIGKILL)
    return proc.wait(timeout=60)


# ------------------------------------------------------------------------------------------------------------------
# lerobot-train
# ------------------------------------------------------------------------------------------------------------------
# lerobot-train, except that when it saves the weights of checkpoint `PF_STOP_IN`, it writes half of
# model.safetensors (as a kill in the middle of that write leaves it), then the marker, then waits to be killed.
TRAIN_STOPPING_MID_SAVE = r"""
import os, sys, time
from pathlib import Path
import lerobot.policies.pretrained as pretrained
marker, stop_in = Path(os.environ["PF_MARKER"]), os.environ["PF_STOP_IN"]
original = pretrained.save_torch_state_dict
def save_then_stop(state_dict, save_directory, **kwargs):
    original(state_dict, save_directory, **kwargs)
    if Path(save_directory).parent.name == stop_in:
        weights = Path(save_directory) / "model.safetensors"
        data = weights.read_bytes()
        weights.write_bytes(data[: len(data) // 2])
        marker.write_text(str(os.getpid()))
        time.sleep(600)
pretrained.save_torch_state_dict = save_then_stop
from lerobot.scripts.lerobot_train import main
sys.argv = ["lerobot-train", *sys.argv[1:]]
main()
"""


def train_cmd(base_dir: Path, pairs_dir: Path, out: Path, *launcher: str) -> list[str]:
    return [sys.executable, *launcher, "--policy.type=prefflow", f"--policy.base_path={base_dir}",
            f"--dataset.repo_id={PAIRS_REPO}", f"--dataset.root={pairs_dir}", "--policy.device=cpu",
            "--policy.push_to_hub=false", "--trackio.enable=false", "--num_workers=0", f"--output_dir={out}",
            "--steps=6", "--save_freq=2", "--batch_size=8", "--seed=7"]


def weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    return load_file(str(checkpoint / "pretrained_model" / "model.safetensors"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory, base_dir, pairs_dir):
    """An uninterrupted run and one killed while it writes checkpoint 000004's weights, run side by side."""
    d = tmp_path_factory.mktemp("kill_train")
    script = d / "train_stopping_mid_save.py"
    script.write_text(TRAIN_STOPPING_MID_SAVE)
    marker = d / "marker"
    with open(d / "whole.log", "w") as whole_log, open(d / "killed.log", "w") as killed_log:
        whole = subprocess.Popen(train_cmd(base_dir, pairs_dir, d / "whole", "-m", "lerobot.scripts.lerobot_train"),
                                 env=child_env(), stdout=whole_log, stderr=whole_log)
        killed = subprocess.Popen(train_cmd(base_dir, pairs_dir, d / "killed", str(script)),
                                  env=child_env(PF_MARKER=str(marker), PF_STOP_IN="000004"),
                                  stdout=killed_log, stderr=killed_log)
        try:
            wait_for(marker, killed, d / "killed.log")
            killed_rc = kill9(killed)
            whole_rc = whole.wait(timeout=300)
        finally:
            for proc in (whole, killed):
                if proc.poll() is None:
                    proc.kill()
    assert whole_rc == 0, (d / "whole.log").read_text()[-3000:]
    return {"dir": d, "killed_rc": killed_rc, "whole": d / "whole" / "checkpoints",
            "killed": d / "killed" / "checkpoints"}


def test_train_killed_mid_save_leaves_last_on_the_complete_checkpoint(runs):
    assert runs["killed_rc"] == -signal.SIGKILL
    checkpoints = runs["killed"]
    assert os.readlink(checkpoints / "last") == "000002"  # LeRobot moves `last` only after a checkpoint is written
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000002", "000004", "last"]
    complete = checkpoints / "000002"
    assert json.loads((complete / "training_state" / "training_step.json").read_text())["step"] == 2
    assert {p.name for p in (complete / "training_state").iterdir()} >= {
        "optimizer_state.safetensors", "optimizer_param_groups.json", "rng_state.safetensors",
        "scheduler_state.json", "training_step.json"}
    for key, value in weights(complete).items():  # the complete checkpoint is the uninterrupted run's, to the bit
        assert torch.equal(value, weights(runs["whole"] / "000002")[key])
    # The cut-off one: config.json and half a model.safetensors, no training_state, no processors. LeRobot itself
    # would not resume from it (no training_state); prefflow-push refuses it, naming the file.
    cut = checkpoints / "000004"
    assert sorted(p.name for p in cut.iterdir()) == ["pretrained_model"]
    assert sorted(p.name for p in (cut / "pretrained_model").iterdir()) == ["config.json", "model.safetensors"]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), \
            pytest.raises(SystemExit) as exit_info:
        prefflow_push.main([str(cut), "--dry_run", str(runs["dir"] / "staged_cut"), "--no_metrics"])
    assert exit_info.value.code == 2
    assert str(cut / "pretrained_model" / "model.safetensors") in err.getvalue()
    assert "cut short or damaged" in err.getvalue() and "checkpoints/last" in err.getvalue()
    assert not (runs["dir"] / "staged_cut").exists()


def test_train_resumed_after_the_kill_ends_with_the_uninterrupted_weights(runs):
    checkpoints = runs["killed"]
    resumed = subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_train", "--resume=true",
                              f"--config_path={checkpoints / 'last' / 'pretrained_model' / 'train_config.json'}"],
                             env=child_env(), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "Resuming data order at epoch 0, sample 16" in resumed.stderr  # LeRobot 0.7's sample-exact resume
    assert os.readlink(checkpoints / "last") == "000006"
    # Bit-identical to the run that was never killed, at the rewritten 000004 and at the end: the RNG state, the
    # optimizer and scheduler states and the sampler position all come back from training_state/.
    for step in ("000004", "000006"):
        ours, theirs = weights(checkpoints / step), weights(runs["whole"] / step)
        assert ours.keys() == theirs.keys() and all(k.startswith("scorer.") for k in ours)
        for key in ours:
            assert torch.equal(ours[key], theirs[key]), (step, key)
    assert json.loads((checkpoints / "000006" / "training_state" / "training_step.json").read_text())["step"] == 6


# ------------------------------------------------------------------------------------------------------------------
# prefflow-push --dry_run
# ------------------------------------------------------------------------------------------------------------------
# prefflow-push, stopped (marker, then a wait for the kill) when it renders the card: the scorer's files are staged.
PUSH_STOPPING_WHILE_STAGING = r"""
import os, sys, time
from pathlib import Path
import lerobot_prefflow.policies.prefflow.publishing as publishing
marker = Path(os.environ["PF_MARKER"])
def stop(*args, **kwargs):
    marker.write_text(str(os.getpid()))
    time.sleep(600)
publishing.render_model_card = stop
from lerobot_prefflow.scripts.prefflow_push import main
main(sys.argv[1:])
"""


def test_push_dry_run_killed_while_staging_leaves_no_target_and_the_rerun_stages_it(runs, tmp_path):
    checkpoint = runs["whole"] / "last"
    target = tmp_path / "staged"
    script = tmp_path / "push_stopping.py"
    script.write_text(PUSH_STOPPING_WHILE_STAGING)
    marker, log = tmp_path / "marker", tmp_path / "push.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, str(script), str(checkpoint), "--dry_run", str(target),
                                 "--no_metrics"], env=child_env(PF_MARKER=str(marker)), stdout=fh, stderr=fh)
    try:
        wait_for(marker, proc, log)
        assert kill9(proc) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not target.exists()  # before: DIR itself, with the scorer's files and no card
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".staged.")]
    assert leftovers == [f".staged.partial-{proc.pid}"]
    assert (tmp_path / leftovers[0] / "model.safetensors").is_file()  # it was killed with the files staged

    with contextlib.redirect_stdout(io.StringIO()) as out:
        prefflow_push.main([str(checkpoint), "--dry_run", str(target), "--no_metrics"])
    staged = sorted(p.relative_to(target).as_posix() for p in target.rglob("*") if p.is_file())
    assert {"README.md", "config.json", "model.safetensors", "policy_preprocessor.json",
            "policy_postprocessor.json", "train_config.json"} <= set(staged)
    assert all(name in out.getvalue() for name in staged)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".staged.")) == []  # the stale one too
    # An existing folder that is not an earlier dry run is refused, not replaced
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_info:
        prefflow_push.main([str(checkpoint), "--dry_run", str(other), "--no_metrics"])
    assert exit_info.value.code == 2 and "is not an earlier dry run" in err.getvalue()
    assert (other / "notes.txt").read_text() == "keep me"
    # … and an earlier dry run's folder is replaced whole
    with contextlib.redirect_stdout(io.StringIO()):
        prefflow_push.main([str(checkpoint), "--dry_run", str(target), "--no_metrics"])
    assert sorted(p.relative_to(target).as_posix() for p in target.rglob("*") if p.is_file()) == staged


# ------------------------------------------------------------------------------------------------------------------
# prefflow-bench stages
# ------------------------------------------------------------------------------------------------------------------
# One stage of a benchmark run (`run_stage`), whose build writes part of its result, then the marker, then waits
# to be killed (`PF_WHERE=build`); or a build that finishes, stopped in `replace_folder` between its two renames
# (`PF_WHERE=rename`: the old result moved aside, the new one not yet in place).
STAGE_STOPPING = r"""
import os, sys, time, types
from pathlib import Path
# stages.py and atomic.py need nothing of the package: skip its __init__ (LeRobot's imports, seconds of CPU)
package = types.ModuleType("lerobot_prefflow")
package.__path__ = [os.environ["PF_PACKAGE"]]
sys.modules["lerobot_prefflow"] = package
import lerobot_prefflow.experiments.stages as stages
out, marker, where, value = Path(sys.argv[1]), Path(os.environ["PF_MARKER"]), os.environ["PF_WHERE"], sys.argv[2]
def stop():
    marker.write_text(str(os.getpid()))
    time.sleep(600)
def build(tmp):
    (tmp / "result.txt").write_text(value)
    if where == "build":
        stop()
    return {"value": value}
if where == "rename":
    original_rename = Path.rename
    def rename(self, target):
        moved = original_rename(self, target)
        if ".old-" in Path(target).name:
            stop()
        return moved
    Path.rename = rename
stages.run_stage("pairs", out, {"value": value}, build)
"""


def run_stage_child(tmp_path: Path, out: Path, value: str, where: str) -> int:
    script = tmp_path / "stage_stopping.py"
    script.write_text(STAGE_STOPPING)
    marker, log = tmp_path / f"marker_{where}_{value}", tmp_path / f"stage_{where}_{value}.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, str(script), str(out), value],
                                env=child_env(PF_MARKER=str(marker), PF_WHERE=where,
                                              PF_PACKAGE=str(REPO / "lerobot_prefflow")), stdout=fh, stderr=fh)
    try:
        wait_for(marker, proc, log)
        return kill9(proc)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_stage_killed_inside_its_build_leaves_only_partial_and_is_rebuilt(tmp_path):
    from lerobot_prefflow.experiments.stages import STAGE_FILE, run_stage

    out = tmp_path / "usb" / "pairs"
    out.parent.mkdir()
    assert run_stage_child(tmp_path, out, "v1", "build") == -signal.SIGKILL
    assert not out.exists()
    partial = out.with_name("pairs.partial")
    assert (partial / "result.txt").read_text() == "v1" and not (partial / STAGE_FILE).exists()
    builds = []

    def build(tmp):
        builds.append(tmp)
        (tmp / "result.txt").write_text("v1")
        return {"value": "v1"}

    result = run_stage("pairs", out, {"value": "v1"}, build)
    assert len(builds) == 1 and not result.skipped  # rebuilt, from scratch
    assert json.loads((out / STAGE_FILE).read_text())["key"] == result.key and not partial.exists()
    assert run_stage("pairs", out, {"value": "v1"}, build).skipped and len(builds) == 1  # then cached


def test_stage_killed_between_the_renames_keeps_the_finished_result(tmp_path):
    """A rebuild (new inputs) that finished and was killed after the old result was moved aside, before the new one
    took its place: the rerun moves the finished one into place instead of building it again, and deletes the old."""
    from lerobot_prefflow.experiments.stages import STAGE_FILE, run_stage

    out = tmp_path / "pairs"

    def build_v1(tmp):
        (tmp / "result.txt").write_text("v1")

    run_stage("pairs", out, {"value": "v1"}, build_v1)
    assert run_stage_child(tmp_path, out, "v2", "rename") == -signal.SIGKILL
    assert not out.exists()  # the moment of the kill: the old result aside, the new one in `.partial`
    assert len(list(tmp_path.glob(".pairs.old-*"))) == 1
    assert (out.with_name("pairs.partial") / STAGE_FILE).is_file()

    def never(tmp):
        raise AssertionError("the finished build was redone")

    result = run_stage("pairs", out, {"value": "v2"}, never)
    assert result.skipped and (out / "result.txt").read_text() == "v2" and result.info["value"] == "v2"
    assert list(tmp_path.glob(".pairs.old-*")) == [] and not out.with_name("pairs.partial").exists()
