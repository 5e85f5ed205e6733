"""`benchmarks/` as a tool: every script answers `--help` (as a file and as a module), the committed sweep grids
name real config fields, and `python -m benchmarks.sweep` runs a tiny grid, caches its cells, refuses evaluation
seeds without `--allow-evaluation-seeds` and refuses an unknown override field, naming the valid ones."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (REPO / "benchmarks").glob("*.py")
                 if p.name not in {"__init__.py", "common.py", "soak.py"})  # soak.py: tests/faults/test_soak_smoke.py
GRIDS = sorted((REPO / "configs" / "sweeps").glob("*.json"))
SIM_CAMERAS = ["observation.images.wrist", "observation.images.front", "observation.images.side"]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_every_benchmark_answers_help_without_loading_torch(script):
    # `-c` runs the script as a file would run, then says whether torch was imported on the way
    code = (f"import runpy, sys; sys.argv = [{str(script)!r}, '--help']\n"
            f"try:\n    runpy.run_path({str(script)!r}, run_name='__main__')\n"
            "except SystemExit as e:\n    assert e.code in (0, None), e.code\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO TORCH')")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage:" in proc.stdout and proc.stdout.rstrip().endswith("NO TORCH"), proc.stdout[-500:]


def test_benchmarks_run_as_modules_too():
    proc = subprocess.run([sys.executable, "-m", "benchmarks.sweep", "--help"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "--allow-evaluation-seeds" in proc.stdout, proc.stderr[-2000:]


def test_the_committed_grids_expand_and_name_config_fields():
    from lerobot_prefflow.policies.pi05_small import PI05SmallConfig
    from lerobot_prefflow.policies.prefflow import PrefflowConfig

    from benchmarks import sweep

    from lerobot_prefflow.experiments.controls import CONTROL_KEYS

    from lerobot_prefflow.guidance_config import GuidanceConfig

    # config fields (prefflow's guidance ones as `guidance.<name>`), plus the controls the benchmark applies as
    # policy wrappers (experiments/controls.py)
    fields = ({f.name for cls in (PrefflowConfig, PI05SmallConfig) for f in dataclasses.fields(cls)}
              | {f"guidance.{f.name}" for f in dataclasses.fields(GuidanceConfig)} | set(CONTROL_KEYS))
    assert len(GRIDS) >= 8
    for path in GRIDS:
        grid = sweep.load_grid(path)
        grid["params"] = {k: 1.0 if v is None else v for k, v in grid["params"].items()}
        cells = sweep.expand(grid)
        assert cells, path.name
        for cell in cells:
            assert set(cell["overrides"]) <= fields, (path.name, cell["label"])


@pytest.fixture(scope="module")
def sim_base(tmp_path_factory) -> Path:
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint
    from lerobot_prefflow.sim.configuration import ACTION_DIM, STATE_DIM

    return write_pi05_small_checkpoint(tmp_path_factory.mktemp("sweepbase") / "base", SIM_CAMERAS, STATE_DIM,
                                       ACTION_DIM)


def write_grid(path: Path, **fields) -> Path:
    grid = {"task": "usb", "split": "deploy", "episodes": 1, "episode_length": 3, "batch_size": 1,
            "flow_steps": [1, 2], "overrides": [{}], "plot": {"x": "flow_steps"}, **fields}
    path.write_text(json.dumps(grid))
    return path


def test_sweep_writes_its_table_and_json_and_reuses_finished_cells(sim_base, tmp_path):
    from benchmarks import sweep

    grid, out = write_grid(tmp_path / "tiny.json"), tmp_path / "out"
    argv = ["--grid", str(grid), "--policy.path", str(sim_base), "--out", str(out)]
    rows = sweep.main(argv)
    assert [(r["flow_steps"], r["episodes"], r["cached"]) for r in rows] == [(1, 1, False), (2, 1, False)]
    assert rows[0]["seeds"] == [200_000]  # validation seeds by default
    table = (out / "table.md").read_text()
    assert "95 % Wilson" in table and "validation seeds 200000" in table and table.count("| 0/1 | [0, 79] % |") == 2
    saved = json.loads((out / "results.json").read_text())
    assert [r["flow_steps"] for r in saved["rows"]] == [1, 2] and saved["rows"][0]["per_seed"] == [False]
    assert saved["rows"][0]["median_final_misalignment_mm"] is not None
    pytest.importorskip("matplotlib")
    assert (out / "plot.png").stat().st_size > 0

    stages = sorted((out / "cells").glob("*/stage.json"))
    assert len(stages) == 2
    before = [p.stat().st_mtime_ns for p in stages]
    again = sweep.main(argv)
    assert [r["cached"] for r in again] == [True, True]
    assert [p.stat().st_mtime_ns for p in stages] == before
    assert [r["per_seed"] for r in again] == [r["per_seed"] for r in rows]
    # a cell is found by what it is, not by its place in the grid: a narrower grid reuses it too
    (only,) = sweep.main([*argv, "--flow-steps", "2"])
    assert only["cached"] and only["index"] == 0 and only["dir"] == again[1]["dir"]


def test_sweep_refuses_evaluation_seeds_without_the_flag(tmp_path, capsys):
    from benchmarks import sweep

    for purpose in ("evaluation", "final"):
        grid = write_grid(tmp_path / f"{purpose}.json", purpose=purpose, policies={"p": str(tmp_path)})
        with pytest.raises(SystemExit) as exc:
            sweep.main(["--grid", str(grid), "--list"])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert f"'{purpose}' seeds" in err and "--allow-evaluation-seeds" in err
        assert sweep.main(["--grid", str(grid), "--list", "--allow-evaluation-seeds"]) == []
    # a validation grid asked for evaluation seeds on the command line is refused the same way
    with pytest.raises(SystemExit):
        sweep.main(["--grid", str(write_grid(tmp_path / "v.json")), "--purpose", "evaluation", "--list"])


def test_sweep_names_the_valid_fields_of_an_unknown_override(sim_base, tmp_path, capsys):
    from benchmarks import sweep

    grid = write_grid(tmp_path / "typo.json", overrides=[{"num_inference_step": 3}])
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--grid", str(grid), "--policy.path", str(sim_base), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "'num_inference_step' is not a field of policy" in err and "type pi05_small" in err
    assert "did you mean num_inference_steps" in err and "valid fields:" in err and "chunk_size" in err
    assert not (tmp_path / "out").exists()  # refused before anything ran


def test_the_diagnostic_samplers_pi05_variant_is_the_adapters_own_chunk(sim_base):
    """flow_steps_samplers.py samples through public calls; its `pi05` variant must be what lerobot-eval runs."""
    import numpy as np
    import torch

    from benchmarks.flow_steps_samplers import VariantSampler
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim import make_env

    adapter = LeRobotPolicyAdapter(sim_base, env_config_for("usb", "deploy", 64, 3),
                                   overrides={"num_inference_steps": 2})
    env = make_env("usb", "deploy", 64, 3)
    try:
        obs = [env.reset(seed=200_000)[0]]
        task = env.unwrapped.task_description
        chunks = {name: sampler.act_chunks(obs, task, [torch.Generator().manual_seed(200_000)])
                  for name, sampler in (("adapter", adapter), ("pi05", VariantSampler(adapter, "pi05", 2, None)),
                                        ("pad", VariantSampler(adapter, "pad_on_path", 2, None)))}
    finally:
        env.close()
    np.testing.assert_array_equal(chunks["pi05"], chunks["adapter"])
    assert not np.allclose(chunks["pad"], chunks["adapter"])  # the padded dims matter after the first step
