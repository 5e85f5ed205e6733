"""Combining prefflow-bench runs of several training seeds."""

from __future__ import annotations

import copy
import json

import pytest

from lerobot_prefflow.experiments import seeds


def _run(seed: int, prefflow: dict[str, int], frozen: int = 25) -> dict:
    tasks = list(prefflow)
    cell = lambda k: {"success_rate": k / 50, "successes": k, "episodes": 50,  # noqa: E731
                      "outcomes": [[300000 + i, i < k] for i in range(50)]}
    return {"preset": {"name": "paper", "training_seeds": [seed], "eval_episodes": 50, "tasks": tasks,
                       "takeover_episodes": 50},
            "tasks": tasks, "chosen_lambda": {t: 0.5 for t in tasks},
            "data_curve": {"sizes": [0, 50], "mean_success": [50.0, 90.0 + seed]},
            "methods": {"frozen": {t: cell(frozen) for t in tasks},
                        "prefflow": {t: cell(k) for t, k in prefflow.items()}}}


def test_cells_pool_the_trials_of_every_seed_and_means_average_tasks_per_seed(tmp_path):
    a, b = _run(0, {"usb": 45, "sata": 40}), _run(1, {"usb": 35, "sata": 50})
    combined = seeds.combine([a, b])
    usb = combined["methods"]["prefflow"]["tasks"]["usb"]
    assert usb["per_seed"] == [90.0, 70.0]
    assert usb["pooled"]["successes"] == 80 and usb["pooled"]["episodes"] == 100 and usb["pooled"]["rate"] == 80.0
    lo, hi = usb["pooled"]["ci"]
    assert 70.0 < lo < 80.0 < hi < 87.0
    assert combined["methods"]["prefflow"]["mean_per_seed"] == [85.0, 85.0]
    assert combined["methods"]["frozen"]["mean"] == 50.0
    assert "interv_bc" not in combined["methods"]  # rows a run lacks are left out
    assert combined["data_curve"]["sizes"] == [0, 50]
    assert combined["data_curve"]["mean_success_per_seed"] == [[50.0, pytest.approx(85.0)], [50.0, pytest.approx(85.0)]]

    paths = []
    for i, run in enumerate((a, b)):
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(json.dumps(run))
    out = tmp_path / "seeds.md"
    assert seeds.main([*map(str, paths), f"--out={out}"]) == 0
    text = out.read_text()
    assert "| **PreferenceFlow** | 90 / 70 → 80 [71, 87] | 80 / 100 → 90 [83, 94] | 85.0 / 85.0 | 85.0 |" in text
    assert json.loads(out.with_suffix(".json").read_text())["seeds"] == [0, 1]
    assert f"    python -m lerobot_prefflow.experiments.seeds {paths[0]} {paths[1]} --out {out}" in text  # the command


def test_runs_of_different_protocols_or_the_same_seed_are_refused(tmp_path, capsys):
    a = _run(0, {"usb": 45})
    other = copy.deepcopy(a)
    other["preset"]["training_seeds"] = [1]
    other["preset"]["eval_episodes"] = 20
    with pytest.raises(ValueError, match=r"differ in \['eval_episodes'\]"):
        seeds.combine([a, other])
    with pytest.raises(ValueError, match="repeat"):
        seeds.combine([a, copy.deepcopy(a)])
    more = _run(1, {"usb": 40, "sata": 30})  # a run with a task the other lacks: combined over the common ones
    combined = seeds.combine([a, more])
    assert combined["tasks"] == ["usb"] and combined["tasks_left_out"] == ["sata"]
    assert combined["methods"]["prefflow"]["mean_per_seed"] == [90.0, 80.0]
    with pytest.raises(ValueError, match="no task"):
        seeds.combine([a, _run(1, {"sata": 30})])
    with pytest.raises(SystemExit):
        seeds.main([str(tmp_path / "missing.json"), str(tmp_path / "b.json"), f"--out={tmp_path / 'x.md'}"])
    assert "no such results file" in capsys.readouterr().err


def test_every_method_is_paired_against_preferenceflow_and_outcomes_are_required(tmp_path, capsys):
    a, b = _run(0, {"usb": 45, "sata": 40}), _run(1, {"usb": 35, "sata": 50})
    paired = seeds.combine([a, b])["paired"]
    frozen = paired["methods"]["frozen"]
    # frozen succeeds on the first 25 seeds, PreferenceFlow on the first k >= 25: every discordant pair is its
    assert frozen["mcnemar"]["usb"] == {"method_only": 0, "reference_only": 20 + 10, "pairs": 100,
                                        "p": pytest.approx(2 * 0.5 ** 30)}
    assert frozen["vs_reference"]["difference_pp"] == pytest.approx(50.0 - 85.0)
    lo, hi = frozen["vs_reference"]["ci_pp"]
    assert lo < -35.0 < hi < 0
    paths = []
    for i, run in enumerate((a, b)):
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(json.dumps(run))
    assert seeds.main([*map(str, paths), f"--out={tmp_path / 's.md'}"]) == 0
    assert "## Paired against PreferenceFlow" in (tmp_path / "s.md").read_text()
    del b["methods"]["frozen"]["usb"]["outcomes"]
    paths[1].write_text(json.dumps(b))
    with pytest.raises(SystemExit):
        seeds.main([*map(str, paths), f"--out={tmp_path / 't.md'}"])
    err = capsys.readouterr().err
    assert "r1.json: frozen on usb has no per-episode outcomes" in err
    assert seeds.main([*map(str, paths), f"--out={tmp_path / 't.md'}", "--no-paired"]) == 0


def test_the_targets_compare_each_method_with_the_frozen_base_and_need_the_paired_interval(tmp_path):
    def with_rows(run, constant, shuffled, bc):
        cell = lambda k: {"success_rate": k / 50, "successes": k, "episodes": 50,  # noqa: E731
                          "outcomes": [[300000 + i, i < k] for i in range(50)]}
        for key, k in (("constant", constant), ("shuffled_context", shuffled), ("interv_bc", bc)):
            run["methods"][key] = {t: cell(k) for t in run["tasks"]}
        return run

    # frozen 25/50 = 50 %; constant 54 % (+4, met), shuffled 64 % (+14, missed), BC 48 % (−2, missed),
    # PreferenceFlow 85 % (+35 with a paired interval well above 0, met)
    a = with_rows(_run(0, {"usb": 45, "sata": 40}), 27, 32, 24)
    b = with_rows(_run(1, {"usb": 35, "sata": 50}), 27, 32, 24)
    rows = {r["method"]: r for r in seeds.combine([a, b])["targets"]}
    assert rows["constant"]["delta_pp"] == pytest.approx(4.0) and rows["constant"]["met"]
    assert rows["shuffled_context"]["delta_pp"] == pytest.approx(14.0) and not rows["shuffled_context"]["met"]
    assert rows["interv_bc"]["delta_pp"] == pytest.approx(-2.0) and not rows["interv_bc"]["met"]
    lo, hi = rows["prefflow"]["paired_ci_pp"]
    assert rows["prefflow"]["delta_pp"] == pytest.approx(35.0) and 0 < lo < 35.0 < hi and rows["prefflow"]["met"]
    # +20 pp on the mean is not enough when the paired interval reaches below 0: frozen 10/50, PreferenceFlow 5/50
    # on one seed (−10 pp) and 50/50 on the other (+80 pp); a bootstrap draw of the first seed twice is negative
    c, d = _run(0, {"usb": 5}, frozen=10), _run(1, {"usb": 50}, frozen=10)
    row = seeds.combine([c, d])["targets"][0]
    assert row["method"] == "prefflow" and row["delta_pp"] == pytest.approx(35.0)
    assert row["paired_ci_pp"][0] <= 0 and not row["met"]
    paths = []
    for i, run in enumerate((a, b)):
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(json.dumps(run))
    assert seeds.main([*map(str, paths), f"--out={tmp_path / 's.md'}"]) == 0
    text = (tmp_path / "s.md").read_text()
    assert "| Shuffled context (control) | at most frozen +10 pp | +14.0 | **no** |" in text
    assert "| Constant correction (control) | at most frozen +10 pp | +4.0 | yes |" in text


def test_the_offline_and_rollout_lambda_picks_are_tabled_per_seed_and_task(tmp_path):
    """Issue "Tune without a robot", item 2: per seed and task, both picks and the evaluation success of each."""
    a, b = _run(0, {"usb": 45}), _run(1, {"usb": 35})
    a["tuning"] = {"usb": {"offline_lambda": 0.5, "offline_schedule": "constant", "rollout_lambda": 0.5,
                           "same_as_rollout_pick": True, "validation_success_of_offline": 0.8}}
    b["tuning"] = {"usb": {"offline_lambda": 2.0, "offline_schedule": "constant", "rollout_lambda": 0.5,
                           "same_as_rollout_pick": False, "validation_success_of_offline": 0.6}}
    b["methods"]["prefflow_offline"] = {"usb": {"success_rate": 30 / 50, "successes": 30, "episodes": 50}}
    rows = seeds.combine([a, b], paired=False)["tuning_agreement"]
    assert [(r["seed"], r["offline_lambda"], r["offline_success"], r["rollout_success"]) for r in rows] == [
        (0, 0.5, 0.9, 0.9), (1, 2.0, 0.6, 0.7)]
    text = "\n".join(seeds.tuning_markdown(rows))
    assert "| 1 | usb | 0.5 | 70 | 2.0 (constant) | 60 | -10 |" in text
    assert "Same λ in 1 of 2; mean Δ -5.0 pp over 2 task × seed cells." in text


def test_the_report_plots_offline_score_against_validation_success(tmp_path):
    from lerobot_prefflow.experiments.report import _plot_tuning_agreement

    results = {"tuning": {"usb": {"offline_lambda": 1.0, "rollout_lambda": 0.5,
                                  "validation_sweep": {"0.5": 0.7, "1.0": 0.6},
                                  "offline_scores": [{"weight": w, "schedule": "constant", "gap_closed_mean": g}
                                                     for w, g in ((0.0, 0.0), (0.5, 0.2), (1.0, 0.4))]}}}
    path = tmp_path / "fig.png"
    assert _plot_tuning_agreement(results, ["usb"], path) and path.stat().st_size > 1000
    assert not _plot_tuning_agreement({"tuning": {"usb": None}}, ["usb"], tmp_path / "none.png")


def test_the_extension_is_its_own_row_beside_preferenceflow_and_paired_against_it(tmp_path):
    runs = [_run(0, {"usb": 45}), _run(1, {"usb": 35})]
    for run, k in zip(runs, (40, 50)):
        run["methods"]["prefflow_cross"] = {"usb": copy.deepcopy(run["methods"]["prefflow"]["usb"])}
        run["methods"]["prefflow_cross"]["usb"].update(success_rate=k / 50, successes=k,
                                                      outcomes=[[300000 + i, i < k] for i in range(50)])
    combined = seeds.combine(runs)
    assert combined["methods"]["prefflow_cross"]["tasks"]["usb"]["per_seed"] == [80.0, 100.0]
    assert combined["methods"]["prefflow"]["mean"] == 80.0  # the paper's row is unchanged by the extension
    text = seeds.to_markdown(combined, ["a", "b"])
    lines = text.splitlines()
    ours = lines.index(next(line for line in lines if line.startswith("| **PreferenceFlow** | 90 / 70")))
    assert lines[ours + 1].startswith("| PreferenceFlow + cross-state negatives (extension) | 80 / 100 → 90")
    assert "prefflow_cross" in combined["paired"]["methods"]


def test_episodes_every_seed_replays_identically_are_pooled_once(tmp_path):
    # the frozen base is the same in every seed (same outcomes), PreferenceFlow is not
    combined = seeds.combine([_run(0, {"usb": 45}, frozen=30), _run(1, {"usb": 35}, frozen=30)])
    frozen = combined["methods"]["frozen"]["tasks"]["usb"]["pooled"]
    ours = combined["methods"]["prefflow"]["tasks"]["usb"]["pooled"]
    assert frozen["episodes"] == 50 and frozen["successes"] == 30 and frozen["same_episodes_in_every_seed"]
    assert ours["episodes"] == 100 and not ours["same_episodes_in_every_seed"]
    text = seeds.to_markdown(combined, ["a", "b"])
    assert "| Frozen pi05_small | 60 / 60 → 60 [46, 72] † |" in text


def test_a_run_written_before_a_setting_existed_combines_with_one_that_has_its_default():
    old, new = _run(0, {"usb": 45}), _run(1, {"usb": 35})
    new["preset"]["base_overrides"] = []  # the default, written by a later version
    assert seeds.combine([old, new])["seeds"] == [0, 1]
    new["preset"]["base_overrides"] = ["policy.vision_width=64"]
    with pytest.raises(ValueError, match="base_overrides"):
        seeds.combine([old, new])
