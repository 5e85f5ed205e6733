"""`prefflow-bench --preset=quick`, as `scripts/quick.sh` runs it: the shipped base, then every later stage for real.

The run here is the quick preset at smaller sizes (`--set`, fewer episodes and steps): the same pipeline path,
shipped-base loading included, in a couple of minutes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
SMALLER = ["--set=demos=4", "--set=takeover_episodes=4", "--set=scorer_steps=10", "--set=scorer_batch=8",
           "--set=val_episodes=2", "--set=eval_episodes=4", "--set=data_sizes=[0,4]", "--set=episode_length=60",
           "--set=gate_drift_after=20", "--set=latency_repeats=2", "--set=guidance_grid=[0.5,1.0]"]


def bench_env(work: Path) -> dict:
    return dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), WANDB_MODE="disabled",
                HF_LEROBOT_HOME=str(work / "lerobot_home"), PREFFLOW_CACHE=str(work / "cache"))


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("bench")
    # No --workdir: the default, relative `outputs/bench/quick`, exactly as the README's command runs it.
    proc = subprocess.run([str(BIN / "prefflow-bench"), "--preset=quick", *SMALLER],
                          cwd=work, env=bench_env(work), capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    out = work / "outputs" / "bench" / "quick"
    (out / "console.txt").write_text(proc.stdout + proc.stderr)  # what the terminal showed
    return out


def test_the_console_is_short_and_ends_with_the_methods_and_their_intervals(quick_run):
    """A line per stage kind, no library or encoder output (that is in the logs), then Table I's four rows: the
    frozen base, both controls and PreferenceFlow."""
    lines = (quick_run / "console.txt").read_text().split("\n")
    assert len(lines) < 60, "\n".join(lines)
    text = "\n".join(lines)
    for noise in ("Svt[", "[mp4 @", "libx264", "Map:", "lerobot.configs", "WARNING", "Traceback"):
        assert noise not in text, noise
    kinds = [line.split()[1] for line in lines if line.startswith("  usb")]
    assert kinds == ["demos", "base", "takeovers", "pairs", "scorers", "evaluations"], text
    rows = [next(line for line in lines if line.strip().startswith(name))
            for name in ("Frozen base", "Constant correction", "Shuffled context", "PreferenceFlow ")]
    for row in rows:  # k/n [lo, hi] %: the 95 % Wilson interval of each
        assert "/4 [" in row and row.endswith("] %"), row
    assert not any(line.strip().startswith(("Intervention BC", "QGF")) for line in lines)
    assert any(line.startswith("report:") and line.endswith("results.md") for line in lines)
    demos_log = (quick_run / "usb" / "demos" / "stage.log").read_text()
    assert "Svt[" not in demos_log and "moov atom" not in demos_log  # the encoders print no banner (quiet.py)


def test_the_base_is_the_shipped_one_and_the_later_stages_ran(quick_run):
    from lerobot_prefflow.experiments.shipped_base import fingerprint, provenance, shipped_base_dir

    task, deployed_dir = quick_run / "usb", quick_run / "usb" / "deploy_cells"  # deployment stages by split
    base = json.loads((task / "base" / "stage.json").read_text())
    shipped = provenance("usb")
    assert base["inputs"] == {"shipped_base": "usb", "sha256": shipped["sha256"]}
    assert base["info"]["sha256"] == shipped["sha256"] == fingerprint(task / "base" / "model")
    assert not list((task / "base").rglob("train_base.log"))  # nothing was trained for the base
    assert (task / "base" / "model" / "model.safetensors").read_bytes() == (
        shipped_base_dir("usb") / "model.safetensors").read_bytes()
    deployed = task / "deployed_base" / "model"  # every method samples with pi05's 10 flow steps
    assert json.loads((deployed / "config.json").read_text())["num_inference_steps"] == 10
    assert (deployed / "model.safetensors").resolve() == (task / "base" / "model" / "model.safetensors").resolve()
    takeovers = json.loads((deployed_dir / "takeovers" / "stage.json").read_text())["info"]
    assert takeovers["episodes"] == 4
    pairs = json.loads((deployed_dir / "pairs" / "stage.json").read_text())["info"]
    assert pairs["pairs"] > 0 and pairs["anchors"] > 0
    # One scorer, on the feature source the preset names (no ranking, no default-source scorer beside it).
    assert {p.name for p in (deployed_dir / "scorers").iterdir() if (p / "stage.json").is_file()} == {"prefix_both_s0"}
    scorer_cfg = json.loads((deployed_dir / "scorers" / "prefix_both_s0" / "model" / "config.json").read_text())
    assert scorer_cfg["feature_source"] == "prefix_both"
    assert Path(scorer_cfg["base_path"]).resolve() == deployed.resolve()
    assert not (deployed_dir / "baselines").exists()
    frozen = json.loads((deployed_dir / "evals" / "frozen_evaluation_default" / "result.json").read_text())
    assert len(frozen["seeds"]) == 4 and all(s >= 300_000 for s in frozen["seeds"])  # evaluation seeds


def test_the_report_has_both_intervals_and_names_the_shipped_base(quick_run):
    from lerobot_prefflow.experiments.shipped_base import provenance

    docs = quick_run / "docs"
    results = json.loads((docs / "results.json").read_text())
    assert set(results["methods"]) == {"frozen", "constant", "shuffled_context", "prefflow"}
    for method in results["methods"]:
        entry = results["methods"][method]["usb"]
        assert entry["episodes"] == 4 and 0 <= entry["successes"] <= 4
    lam = results["chosen_lambda"]["usb"]
    assert lam in results["preset"]["guidance_grid"] and set(results["validation_sweeps"]["usb"]) == {"0.5", "1.0"}
    md = (docs / "results.md").read_text()
    frozen_row = next(line for line in md.splitlines() if line.startswith("| Frozen pi05_small"))
    guided_row = next(line for line in md.splitlines() if line.startswith("| **PreferenceFlow**"))
    assert frozen_row.count("[") == 1 and guided_row.count("[") == 1  # success % [95 % interval]
    assert provenance("usb")["sha256"][:16] in md and "shipped with the package" in md
    assert len(results["videos"]) == 2 and all((docs / v).is_file() for v in results["videos"])
    # the task's results are recorded beside the report, naming the commit that made them
    record = json.loads((docs / "tasks" / "usb.json").read_text())
    assert record["result"]["methods"] == {m: results["methods"][m]["usb"] for m in results["methods"]}
    commit = results["task_records"]["usb"]["git_commit"]
    assert results["task_records"]["usb"]["reused"] is False and f"usb `{commit[:10]}" in md


def test_rerun_is_fully_cached(quick_run, tmp_path):
    proc = subprocess.run([str(BIN / "prefflow-bench"), "--preset=quick", *SMALLER, f"--workdir={quick_run}",
                           "--stage=pairs"], cwd=tmp_path, env=bench_env(tmp_path), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line.split() for line in (proc.stdout + proc.stderr).split("\n") if line.startswith("  usb")]
    assert [line[1] for line in lines] == ["demos", "base", "takeovers", "pairs"]
    assert all("cached" in line and "built" not in line for line in lines)


def test_a_changed_shipped_file_is_refused_with_the_fix(tmp_path):
    from lerobot_prefflow.experiments.shipped_base import install_shipped_base, shipped_base_dir

    root = tmp_path / "shipped"
    shutil.copytree(shipped_base_dir("usb"), root / "usb")
    assert install_shipped_base("usb", tmp_path / "ok", root)["sha256"]
    with open(root / "usb" / "config.json", "a") as f:
        f.write(" ")
    with pytest.raises(ValueError, match="does not match its fingerprint.*reinstall lerobot_policy_prefflow"):
        install_shipped_base("usb", tmp_path / "changed", root)
    with pytest.raises(FileNotFoundError, match="No shipped base for task 'sata'.*shipped: usb.*ship_base"):
        install_shipped_base("sata", tmp_path / "missing", root)


def test_unknown_preset_settings_are_refused(capsys):
    from lerobot_prefflow.scripts import prefflow_bench

    with pytest.raises(SystemExit) as exc:
        prefflow_bench.main(["--preset=quick", "--set=eval_trials=5"])
    assert exc.value.code == 2
    assert "--set 'eval_trials=5'" in capsys.readouterr().err


def test_shipping_with_no_build_reads_finished_stages_only(tmp_path):
    """The ship command beside a running benchmark: it must neither train a base nor touch the run's folders."""
    from lerobot_prefflow.experiments.ship_base import main

    (tmp_path / "usb" / "base.partial").mkdir(parents=True)  # a base stage still training
    with pytest.raises(FileNotFoundError, match="--no-build: .*demos holds no finished demos:usb stage"):
        main(["--preset=main", "--task=usb", f"--workdir={tmp_path}", "--no-build", f"--root={tmp_path / 'out'}"])
    assert sorted(p.name for p in (tmp_path / "usb").iterdir()) == ["base.partial"] and not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="--preset=quick loads a shipped base"):
        main(["--preset=quick", f"--workdir={tmp_path}", f"--root={tmp_path / 'out'}"])


def test_the_model_card_shows_the_runs_results_as_a_small_table(quick_run, tmp_path):
    """`prefflow-push --results <prefflow-bench results.json>`: one row per method and task with successes and
    the Wilson interval, not the results file's raw dicts."""
    results = json.loads((quick_run / "docs" / "results.json").read_text())
    scorer = quick_run / "usb" / "deploy_cells" / "scorers" / "prefix_both_s0" / "model"
    out = tmp_path / "card"
    proc = subprocess.run([str(BIN / "prefflow-push"), str(scorer), "--repo_id=alice/scorer", "--no_metrics",
                           f"--results={quick_run / 'docs' / 'results.json'}", f"--dry_run={out}"],
                          env=bench_env(tmp_path), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    card = (out / "README.md").read_text()
    assert "| method | task | successes | 95 % interval |" in card
    for method, name in (("frozen", "Frozen pi05_small"), ("prefflow", "PreferenceFlow"),
                         ("constant", "Constant correction (control)")):
        k = results["methods"][method]["usb"]["successes"]
        assert f"| {name} | usb | {k}/4 | [" in card, card
    assert "`prefflow-bench --preset=quick`" in card and "split `deploy_cells`" in card
    assert "{'" not in card.split("## Results")[1]  # no raw Python dicts
