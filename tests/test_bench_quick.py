"""`prefflow-bench --preset=quick` end to end: every stage's artifacts and every table of the results file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("bench")
    env = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), WANDB_MODE="disabled",
               HF_LEROBOT_HOME=str(work / "lerobot_home"), PREFFLOW_CACHE=str(work / "cache"))
    # No --workdir: the default, relative `outputs/bench/quick`, exactly as the README's command runs it.
    proc = subprocess.run([str(BIN / "prefflow-bench"), "--preset=quick"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    out = work / "outputs" / "bench" / "quick"
    (out / "console.txt").write_text(proc.stdout + proc.stderr)  # what the terminal showed
    return out


def test_the_console_is_short_and_ends_with_the_result(quick_run):
    """A line per stage kind, no library or encoder output (that is in the logs), then Table I with intervals."""
    lines = (quick_run / "console.txt").read_text().split("\n")
    assert len(lines) < 60, "\n".join(lines)
    text = "\n".join(lines)
    for noise in ("Svt[", "[mp4 @", "libx264", "Map:", "lerobot.configs", "WARNING", "Traceback"):
        assert noise not in text, noise
    for kind in ("demos", "base", "takeovers", "pairs", "scorers", "baselines", "evaluations"):
        assert any(line.split()[1:2] == [kind] for line in lines if line.startswith("  usb")), kind
    frozen = next(line for line in lines if line.strip().startswith("Frozen base"))
    guided = next(line for line in lines if line.strip().startswith("PreferenceFlow "))
    assert "/2 [" in frozen and "] %" in frozen and "/2 [" in guided
    assert any(line.startswith("report:") and line.endswith("results.md") for line in lines)
    assert "Svt[info]" in (quick_run / "usb" / "demos" / "stage.log").read_text()  # the encoders' banner went here


def test_every_stage_produced_its_artifacts(quick_run):
    task = quick_run / "usb"
    for stage in ("demos", "base", "deployed_base", "takeovers", "pairs"):
        assert (task / stage / "stage.json").is_file(), stage
    assert (task / "demos" / "dataset" / "meta" / "info.json").is_file()
    assert (task / "base" / "model" / "model.safetensors").is_file()
    # Every method samples with the preset's flow steps: the deployed base is the trained weights, re-configured.
    deployed = task / "deployed_base" / "model"
    assert json.loads((deployed / "config.json").read_text())["num_inference_steps"] == 10  # pi05's default
    assert (deployed / "model.safetensors").resolve() == (task / "base" / "model" / "model.safetensors").resolve()
    scorer_cfg = json.loads((task / "scorers" / "full_s0" / "model" / "config.json").read_text())
    assert Path(scorer_cfg["base_path"]).resolve() == deployed.resolve()
    takeovers = json.loads((task / "takeovers" / "stage.json").read_text())["info"]
    assert takeovers["episodes"] == 4 and takeovers["episodes_with_takeover"] == 4
    pairs = json.loads((task / "pairs" / "stage.json").read_text())["info"]
    assert pairs["pairs"] > 0 and pairs["anchors"] > 0
    scorers = {p.name for p in (task / "scorers").iterdir() if (p / "stage.json").is_file()}
    assert {"full_s0", "no_cap_s0", "no_zero_s0", "pref_only_s0", "temporal_sa_s0", "random_labels_s0",
            "prefix_embeddings_s0", "data2_s0"} <= scorers
    for name in scorers:
        assert (task / "scorers" / name / "model" / "model.safetensors").is_file()
    for baseline in ("interv_bc_s0", "qgf_s0"):
        assert (task / "baselines" / baseline / "model" / "model.safetensors").is_file()
    evals = list((task / "evals").glob("*/result.json"))
    assert len(evals) >= 15  # Table I–IV methods, validation sweeps and the data curve
    result = json.loads(evals[0].read_text())
    assert len(result["successes"]) == len(result["seeds"]) and all(s >= 300_000 or 200_000 <= s < 300_000
                                                                       for s in result["seeds"])
    # Evaluation episodes run batched, as many together as the stage has (the quick preset's 2 trials).
    frozen = json.loads((task / "evals" / "frozen_evaluation_default" / "result.json").read_text())
    assert frozen["batch_size"] == 2 and len(frozen["seeds"]) == 2


def test_results_have_every_table(quick_run):
    docs = quick_run / "docs"
    md = (docs / "results.md").read_text()
    for heading in ("Table I", "Table II", "Table III", "Table IV", "Frozen features", "Intervention data quantity",
                    "Chunk latency", "per flow step"):
        assert heading in md, heading
    results = json.loads((docs / "results.json").read_text())
    methods = results["methods"]
    for key in ("frozen", "interv_bc", "qgf", "prefflow", "no_cap@fixed", "no_cap@adjusted", "no_zero@fixed",
                "no_zero@adjusted", "pref_only@fixed", "pref_only@adjusted", "temporal_sa", "rerank5",
                "random_labels", "prefix_embeddings"):
        entry = methods[key]["usb"]
        assert entry["episodes"] == 2 and 0 <= entry["successes"] <= 2
    assert results["data_curve"]["sizes"] == [0, 2, 4]
    lam = results["chosen_lambda"]["usb"]
    for variant, lam_v in results["adjusted_lambda"]["usb"].items():  # the best λ ≤ the full model's
        assert lam_v in (0.5, 2.0) and lam_v <= lam
        if lam_v == lam:  # the same trials as the fixed row, not a second run of them
            assert methods[f"{variant}@adjusted"] == methods[f"{variant}@fixed"]
    assert "Adjusted λ per task" in md
    assert results["latency"]["guided_over_base"] > 0
    assert (docs / "figures" / "data_size.png").stat().st_size > 1000
    assert (docs / "figures" / "grad_norm_per_flow_step.png").stat().st_size > 1000
    assert len(results["videos"]) == 2 and all((docs / v).is_file() for v in results["videos"])
    compute = results["compute"]  # every stage the run used, with its build time
    assert {"demos", "base", "deployed_base", "takeovers", "pairs", "scorer", "bc", "rollouts", "qgf", "eval"} <= set(
        compute["per_stage"])
    assert compute["per_stage"]["scorer"]["stages"] == 8  # 7 variants + the 2-episode data-size scorer
    assert compute["total_seconds"] == pytest.approx(sum(k["seconds"] for k in compute["per_stage"].values()))
    assert "## Compute" in md


def test_rerun_is_fully_cached(quick_run, tmp_path):
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled")
    proc = subprocess.run([str(BIN / "prefflow-bench"), "--preset=quick", f"--workdir={quick_run}",
                           "--stage=pairs"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0
    lines = [line.split() for line in (proc.stdout + proc.stderr).split("\n") if line.startswith("  usb")]
    assert [line[1] for line in lines] == ["demos", "base", "takeovers", "pairs"]
    assert all("cached" in line and "built" not in line for line in lines)
