"""The bases shipped in the package: their files match their provenance, which names commands and a commit (no
machine paths), and they read the simulation's one observation schema."""

from __future__ import annotations

import json

import pytest

from lerobot_prefflow.experiments.ship_base import _without_paths
from lerobot_prefflow.experiments.shipped_base import PROVENANCE, SHIPPED_ROOT, fingerprint
from lerobot_prefflow.sim import SIM_VERSION
from lerobot_prefflow.sim.tasks import ACTION_NAMES, STATE_NAMES

SHIPPED = sorted(p.parent.name for p in SHIPPED_ROOT.glob(f"*/{PROVENANCE}"))


def test_the_ship_command_is_recorded_without_this_machines_paths():
    assert _without_paths(["--preset=main", "--task=usb", "--workdir=/work/scratch/x", "--no-build"]) == [
        "--preset=main", "--task=usb", "--workdir=<workdir>", "--no-build"]
    assert _without_paths(["--workdir", "/tmp/w", "--root", "/tmp/r", "--task", "sata"]) == [
        "--workdir=<workdir>", "--root=<root>", "--task", "sata"]


def test_usb_is_shipped():
    assert "usb" in SHIPPED


@pytest.mark.parametrize("task", SHIPPED)
def test_a_shipped_base_matches_its_provenance_and_the_schema(task):
    folder = SHIPPED_ROOT / task
    record = json.loads((folder / PROVENANCE).read_text())
    assert record["sha256"] == fingerprint(folder)
    assert record["task"] == task and record["sim_version"] == SIM_VERSION
    assert record["git_dirty"] is False and len(record["git_commit"]) == 40
    # provenance is shared with the package: commands and a commit, never this machine's folders
    strings = [record["command"], record["ship_command"]]
    assert all("/work/" not in s and "/tmp/" not in s and "/home/" not in s for s in strings), strings
    assert "<workdir>" in record["command"]
    config = json.loads((folder / "config.json").read_text())
    assert config["input_features"]["observation.state"]["shape"] == [len(STATE_NAMES)]
    assert config["output_features"]["action"]["shape"] == [len(ACTION_NAMES)]


def test_a_shipped_bases_saved_pipeline_refuses_an_observation_of_another_schema():
    """The shipped base's own preprocessor (as lerobot-eval / lerobot-rollout load it) names both feature sets."""
    import torch
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_prefflow.policies.feature_check import FeatureMismatchError

    pre = PolicyProcessorPipeline.from_pretrained(SHIPPED_ROOT / "usb", config_filename="policy_preprocessor.json")
    obs = {f"observation.images.{c}": torch.zeros(3, 64, 64) for c in ("wrist", "front", "side")}
    obs.update({"observation.state": torch.zeros(10), "task": "insert the usb connector into the port"})
    with pytest.raises(FeatureMismatchError, match=r"shape \(7,\), but the robot or env gives \(10,\)"):
        pre(obs)


@pytest.mark.slow
def test_the_shipped_base_drives_lerobot_eval_on_the_env(tmp_path):
    """One base for prefflow-bench (tests/test_bench_quick.py), lerobot-rollout on the sim robot
    (tests/test_walkthrough.py) and, here, lerobot-eval on the env."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(tmp_path / "home"), MUJOCO_GL="egl")
    proc = subprocess.run([str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={SHIPPED_ROOT / 'usb'}",
                           "--policy.device=cpu", "--env.type=prefflow_insertion", "--env.task=usb",
                           "--env.split=deploy", "--env.episode_length=40", "--eval.n_episodes=2",
                           "--eval.batch_size=2", "--seed=300000", f"--output_dir={tmp_path / 'eval'}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and "The size of tensor" not in proc.stderr
