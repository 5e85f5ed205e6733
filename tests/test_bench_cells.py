"""prefflow-bench on sim v4's multi-cell deployment: stage folders and keys per split, and Table IV's controls."""

from __future__ import annotations

from pathlib import Path

import pytest

from lerobot_prefflow.experiments.controls import run_controls
from lerobot_prefflow.experiments.pipeline import Benchmark, deploy_fingerprint
from lerobot_prefflow.experiments.presets import PRESETS
from lerobot_prefflow.experiments.stages import StageResult
from lerobot_prefflow.sim.tasks import TASKS

from .conftest import make_policy


def test_the_deploy_split_keeps_its_stage_keys_and_folders(tmp_path):
    # Recorded when SIM_VERSION became 4 (one observation schema): a change to the deploy split's key rebuilds
    # every cached takeover and evaluation, so it must be deliberate (bump SIM_VERSION, then record them here).
    assert {t: deploy_fingerprint(t) for t in TASKS} == {
        "ethernet": "3d4f2676768df927", "usb": "9b2a69e99865adf0", "sata": "74a9f3983cbdad3e",
        "charger": "102a83406f8b8b2d"}
    cells = {t: deploy_fingerprint(t, "deploy_cells") for t in TASKS}
    assert len(set(cells.values())) == len(TASKS)  # each task's multiple reaches its key
    assert not set(cells.values()) & {deploy_fingerprint(t) for t in TASKS}
    paper = Benchmark(PRESETS["paper"], tmp_path)
    assert paper._task_dir("usb") == paper._task_dir("usb", deployed=False) == tmp_path.resolve() / "usb"
    # The cells preset shares the paper preset's demos and bases, and keeps everything deployed apart.
    cells_bench = Benchmark(PRESETS["paper_cells"], tmp_path)
    assert cells_bench._task_dir("usb", deployed=False) == tmp_path.resolve() / "usb"
    assert cells_bench._task_dir("usb") == tmp_path.resolve() / "usb" / "deploy_cells"
    assert PRESETS["paper_cells"].controls and not PRESETS["paper"].controls
    assert PRESETS["paper_cells"].flow_steps == 10 and PRESETS["paper_cells"].tasks == PRESETS["paper"].tasks


class FakeBench:
    """Records each evaluation's overrides; validation success is `rates[scale]`."""

    supported_controls = Benchmark.supported_controls  # the insertion benchmark's

    def __init__(self, preset, rates):
        self.preset, self.rates, self.calls = preset, rates, []

    def evaluate(self, task, model, label, purpose, n, overrides):
        self.calls.append((label, purpose, overrides))
        return StageResult(label, Path("."), "k", True, {"success_rate": self.rates[overrides["action_offset_scale"]]})


def test_controls_deploy_the_full_scorer_with_overrides(base_dir, pairs_dir, processors, tmp_path):
    from lerobot_prefflow.experiments.controls import mean_pair_difference, normalised_offset

    policy = make_policy(base_dir)
    (tmp_path / "scorer").mkdir()
    policy.save_pretrained(tmp_path / "scorer" / "model")
    scorer = StageResult("scorer", tmp_path / "scorer", "s", True, {})
    (tmp_path / "pairs").mkdir()
    (tmp_path / "pairs" / "dataset").symlink_to(pairs_dir)  # a pairs stage's layout
    pairs = StageResult("pairs", tmp_path / "pairs", "p", True, {})
    bench = FakeBench(PRESETS["paper_cells"], {0.5: 0.4, 1.0: 0.6, 2.0: 0.6})
    reported, out = [], {}
    run_controls(bench, "usb", scorer, pairs, 2.0, lambda *a: reported.append(a), out)

    expected = normalised_offset(processors[0], mean_pair_difference(pairs_dir, policy.config.scored_steps))
    assert out["constant_correction"]["offset"] == pytest.approx(expected, abs=1e-5)
    assert out["constant_correction"]["scale"] == 1.0  # the best on validation, the smaller of a tie
    assert [c[1] for c in bench.calls] == ["validation"] * 3
    assert all(c[2]["inference_mode"] == "base" for c in bench.calls)  # no scorer in the constant correction
    (key, model, overrides, _), (key2, model2, overrides2, _) = reported
    assert key == "constant" and model is scorer
    assert overrides == {"inference_mode": "base", "action_offset": out["constant_correction"]["offset"],
                         "action_offset_scale": 1.0}
    assert key2 == "shuffled_context" and model2 is scorer
    assert overrides2 == {"guidance.weight": 2.0, "shuffle_context": True}
