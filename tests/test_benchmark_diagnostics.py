"""Smoke tests of the diagnostics that docs/ cite (issue 32 item 4), in-process so that the file takes seconds.

Every script's `--help` is tested in test_benchmarks.py. Here each script that reads a local checkpoint or dataset
refuses a missing one while parsing its arguments (argparse's exit 2, naming the path: `benchmarks.common.
existing_path`), before any model loads; and `cell_support.py`, which needs no model, runs on a tiny demos folder.
"""

from __future__ import annotations

import importlib
import json
import sys

import numpy as np
import pytest

# script → its arguments, `{missing}` standing for a path that does not exist
MISSING_PATH_ARGS = {
    "base_diagnostics": ["--policy.path={missing}", "--dataset.root={missing}"],
    "base_errors": ["--policy.path={missing}"],
    "cell_probe": ["--policy.path={missing}"],
    "cell_support": ["--demos={missing}"],
    "eval_throughput": ["--model={missing}"],
    "flow_steps_deploy_states": ["--policy.path={missing}"],
    "flow_steps_diagnostics": ["--policy.path={missing}", "--dataset.root={missing}"],
    "flow_steps_samplers": ["--policy.path={missing}"],
    "grad_by_cell": ["--policy.path={missing}"],
    "guidance_shift": ["--policy.path={missing}"],
    "metaworld_bench": ["open-loop", "--policy.path={missing}"],
    "guidance_survival": ["--policy.path={missing}", "--dataset.root={missing}"],
    "parallel_scorers": ["--pairs={missing}", "--base={missing}"],
    "scorer_direction": ["--policy.path={missing}", "--dataset.root={missing}"],
}


@pytest.mark.parametrize("name", sorted(MISSING_PATH_ARGS))
def test_a_missing_checkpoint_or_dataset_is_refused_naming_it(name, tmp_path, monkeypatch, capsys):
    module = importlib.import_module(f"benchmarks.{name}")
    missing = tmp_path / "not_there"
    monkeypatch.setattr(sys, "argv", [name, *(a.format(missing=missing) for a in MISSING_PATH_ARGS[name])])
    with pytest.raises(SystemExit) as stop:
        module.main()
    assert stop.value.code == 2  # argparse's usage error: nothing was loaded
    assert f"{missing}: no such file or folder" in capsys.readouterr().err


def test_cell_support_runs_on_a_tiny_demos_folder(tmp_path, monkeypatch, capsys):
    import pandas as pd

    from benchmarks import cell_support

    # four frames, two of them at the rim (tip z below --rim), their x/y actions at the demo's own target
    states = [np.array([0.0, 0.0, z, 0, 0, 0, 0], np.float32) for z in (0.001, 0.002, 0.05, 0.06)]
    actions = [np.array([0.0, 0.0, 0.0, 0.0], np.float32)] * 4
    (tmp_path / "demos" / "data").mkdir(parents=True)
    pd.DataFrame({"observation.state": states, "action": actions}).to_parquet(
        tmp_path / "demos" / "data" / "file-000.parquet")
    monkeypatch.setattr(sys, "argv", ["cell_support", f"--demos={tmp_path / 'demos'}", "--task=usb",
                                      f"--json={tmp_path / 'out.json'}"])
    cell_support.main()
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["rim_frames"] == 2 and "2 rim frames" in capsys.readouterr().out
    own = next(r for r in out["rows"] if r["where"] == "demo's own target")
    assert own["inserts"] == own["centred"] == 1.0  # every rim action sits exactly on the demo's target
