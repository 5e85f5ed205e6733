"""The PreferenceFlow loop on Meta-World, end to end at toy sizes: `prefflow-bench --preset=metaworld` on a v3 task
(scripted-expert demos, a `pi05_small` base by lerobot-train, disagreement takeovers, prefflow-pairs, the scorer by
lerobot-train, lerobot-eval on `--env.type=prefflow_metaworld`, Table IV's constant correction as a checkpoint of
its own), and the errors it gives before any work.

The loop needs the `[metaworld]` extra and is skipped without it; its numbers are meaningless (4 training steps).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_prefflow import metaworld as mw
from lerobot_prefflow.experiments.pipeline import override_tag
from lerobot_prefflow.scripts import prefflow_bench

BIN = Path(sys.executable).parent
TASK = "reach-v3"  # any v3 task runs; this one's expert finishes in about 50 steps, so the demos fit 60 steps
TOY = ["--set=demos=2", "--set=base_steps=4", "--set=base_batch=4", "--set=takeover_episodes=2",
       "--set=scorer_steps=4", "--set=scorer_batch=4", "--set=val_episodes=1", "--set=eval_episodes=1",
       "--set=guidance_grid=[1.0]", "--set=data_sizes=[0]", "--set=flowdagger_alphas=[]", "--set=image_size=32",
       "--set=episode_length=60", "--set=eval_batch_size=1", "--set=constant_scales=[0.5,1.0]"]


def test_bad_tasks_and_a_missing_extra_are_refused_before_any_work(tmp_path, capsys):
    workdir = tmp_path / "work"
    with pytest.raises(SystemExit) as exit_:
        prefflow_bench.main(["--preset=metaworld", "--tasks=asembly-v3", f"--workdir={workdir}"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "'asembly-v3' is not a Meta-World v3 task" in err and "assembly-v3" in err and "reach-v3" in err
    with pytest.raises(SystemExit):  # an insertion task is no Meta-World task, and the reverse
        prefflow_bench.main(["--preset=quick", "--tasks=assembly-v3", f"--workdir={workdir}"])
    assert "unknown task; choose from ethernet" in capsys.readouterr().err
    if not mw.is_installed():  # this venv has no Meta-World (or a MuJoCo it cannot build on): the fix is named
        with pytest.raises(SystemExit):
            prefflow_bench.main(["--preset=metaworld", "--tasks=assembly-v3", f"--workdir={workdir}"])
        assert "pip install -e '.[metaworld]'" in capsys.readouterr().err
    assert not workdir.exists()


@pytest.mark.slow
@pytest.mark.skipif(not mw.is_installed(), reason="needs the [metaworld] extra "
                    "(PREFFLOW_EXTRAS=sim,bench,test,metaworld bash scripts/setup_env.sh)")
def test_the_loop_runs_end_to_end_on_a_meta_world_task(tmp_path):
    work = tmp_path / "work"
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled", HF_LEROBOT_HOME=str(tmp_path / "home"),
               PREFFLOW_CACHE=str(tmp_path / "cache"))
    proc = subprocess.run([str(BIN / "prefflow-bench"), "--preset=metaworld", f"--tasks={TASK}", f"--workdir={work}",
                           *TOY], capture_output=True, text=True, timeout=1200, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    kinds = [line.split()[1] for line in proc.stdout.splitlines() if line.startswith(f"  {TASK}")]
    assert kinds == ["demos", "base", "takeovers", "pairs", "scorers", "evaluations"], proc.stdout
    root = work / TASK

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    demos = LeRobotDatasetMetadata(f"local/demos_{TASK}", root=root / "demos" / "dataset")
    takeovers = LeRobotDatasetMetadata(f"local/takeovers_{TASK}", root=root / "takeovers" / "dataset")
    assert demos.total_episodes == 2 and takeovers.total_episodes == 2 and demos.fps == 80
    for meta in (demos, takeovers):
        assert {k: tuple(meta.features[k]["shape"]) for k in ("observation.image", "observation.state", "action")} \
            == {"observation.image": (32, 32, 3), "observation.state": (4,), "action": (4,)}
    assert "intervention" not in demos.features and takeovers.features["intervention"]["dtype"] == "bool"
    summary = json.loads((root / "takeovers" / "dataset" / "meta" / "prefflow_takeovers.json").read_text())
    assert summary["takeover"] == {"threshold": 0.5, "hold_steps": None}
    assert all(ep["segments"] for ep in summary["per_episode"])  # every kept episode has a takeover

    assert json.loads((root / "base" / "model" / "config.json").read_text())["type"] == "pi05_small"
    assert json.loads((root / "deployed_base" / "model" / "config.json").read_text())["num_inference_steps"] == 10
    pairs = json.loads((root / "pairs" / "stage.json").read_text())["info"]
    assert pairs["pairs"] > 0 and pairs["anchors"] > 0
    (scorer,) = (root / "scorers").iterdir()
    assert json.loads((scorer / "model" / "config.json").read_text())["type"] == "prefflow"

    report = json.loads((work / "docs" / "results.json").read_text())
    assert set(report["methods"]) == {"frozen", "prefflow", "constant"} and report["preset"]["env"] == "metaworld"
    constant = report["constant_correction"][TASK]
    assert len(constant["offset"]) == 4 and set(constant["validation"]) == {"0.5", "1.0"}
    assert constant["scale"] in (0.5, 1.0)
    tag = f"action_offset{override_tag(constant['offset'])}_action_offset_scale{{}}_inference_modebase"
    results = {d.name: json.loads((d / "result.json").read_text()) for d in (root / "evals").iterdir()}
    assert set(results) == {"frozen_evaluation_default", "prefflow_val_validation_guidance.weight1.0",
                            "prefflow_evaluation_guidance.weight1.0", f"constant_val_validation_{tag.format(0.5)}",
                            f"constant_val_validation_{tag.format(1.0)}",
                            f"constant_evaluation_{tag.format(constant['scale'])}"}
    # The constant correction: lerobot-eval on a checkpoint in its stage folder whose postprocessor adds the offset.
    name = f"constant_evaluation_{tag.format(constant['scale'])}"
    command = results[name]["command"]
    assert f"--policy.path={root / 'evals' / name / 'model'}" in command and "--policy.inference_mode=base" in command
    post = json.loads((root / "evals" / name / "model" / "policy_postprocessor.json").read_text())
    assert post["steps"][0] == {"registry_name": "prefflow_action_offset",
                                "config": {"offset": constant["offset"], "scale": constant["scale"]}}
    assert report["methods"]["constant"][TASK]["episodes"] == 1
    guided = results["prefflow_evaluation_guidance.weight1.0"]
    assert guided["seeds"] == [300_000] and results["prefflow_val_validation_guidance.weight1.0"]["seeds"] == [200_000]
    assert "--env.type=prefflow_metaworld" in guided["command"] and "--policy.guidance.weight=1.0" in guided["command"]
    for name, result in results.items():  # lerobot-eval's own outputs, kept in the stage
        info = json.loads((root / "evals" / name / "eval" / "eval_info.json").read_text())
        assert info["overall"]["n_episodes"] == 1
        assert [(root / "evals" / name / "eval" / v).is_file() for v in result["videos"]] == [True]
