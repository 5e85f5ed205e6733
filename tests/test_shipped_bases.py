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
