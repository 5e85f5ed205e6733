"""How the benchmark tunes every method on validation seeds: λ grids that grow while their top is best,
Intervention BC's (learning rate, steps) grid, ties to the smaller change (experiments/protocol.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from lerobot_prefflow.experiments.presets import PRESETS
from lerobot_prefflow.experiments.protocol import LAMBDA_CAP, choose_bc, choose_lambda
from lerobot_prefflow.experiments.stages import StageResult


class FakeBench:
    """Validation success is `rate(overrides, checkpoint)`; records every evaluation."""

    def __init__(self, preset, rate):
        self.preset, self.rate, self.calls = preset, rate, []

    def evaluate(self, task, model, label, purpose, n, overrides=None, checkpoint="model"):
        self.calls.append((label, purpose, dict(overrides or {}), checkpoint))
        return StageResult(label, Path("."), "k", True, {"success_rate": self.rate(overrides or {}, checkpoint)})


MODEL = StageResult("scorer", Path("."), "s", True, {})


def test_the_lambda_grid_doubles_while_its_largest_value_is_best():
    preset = dataclasses.replace(PRESETS["table1"], guidance_grid=(0.5, 1.0, 2.0))
    peak = 8.0
    bench = FakeBench(preset, lambda o, c: 1.0 - abs(o["guidance.weight"] - peak) / 100)
    lam, sweep = choose_lambda(bench, "usb", MODEL, "qgf", list(preset.guidance_grid))
    assert lam == peak and list(sweep) == [0.5, 1.0, 2.0, 4.0, 8.0, 16.0]  # 16 did not rise: stop
    assert all(c[1] == "validation" for c in bench.calls)


def test_the_grid_stays_as_given_without_extension_or_when_the_top_is_not_best():
    fixed = dataclasses.replace(PRESETS["table1"], guidance_grid=(0.5, 1.0), extend_lambda_grid=False)
    lam, sweep = choose_lambda(FakeBench(fixed, lambda o, c: o["guidance.weight"]), "usb", MODEL, "p", [0.5, 1.0])
    assert lam == 1.0 and list(sweep) == [0.5, 1.0]
    ext = dataclasses.replace(fixed, extend_lambda_grid=True)
    lam, sweep = choose_lambda(FakeBench(ext, lambda o, c: 0.5), "usb", MODEL, "p", [0.5, 1.0])
    assert lam == 0.5 and list(sweep) == [0.5, 1.0]  # a tie: the smaller λ, no extension
    lam, sweep = choose_lambda(FakeBench(ext, lambda o, c: o["guidance.weight"]), "usb", MODEL, "p", [0.5, 1.0])
    assert lam == LAMBDA_CAP and max(sweep) == LAMBDA_CAP  # always rising: stops at the cap


def test_intervention_bc_picks_the_best_rate_and_steps_on_validation_ties_to_the_smaller_change():
    preset = PRESETS["table1"]
    rates = {(1e-4, 200): 0.5, (1e-4, 400): 0.6, (3e-4, 200): 0.6, (3e-4, 400): 0.4}
    stages = {lr: StageResult(f"bc{lr}", Path("."), str(lr), True, {}) for lr in preset.bc_lrs}
    lookup = {id(s): lr for lr, s in stages.items()}

    class Bench(FakeBench):
        def evaluate(self, task, model, label, purpose, n, overrides=None, checkpoint="model"):
            self.calls.append((label, purpose, checkpoint))
            steps = int(checkpoint.split("_")[1])
            return StageResult(label, Path("."), "k", True, {"success_rate": rates[(lookup[id(model)], steps)]})

    bench = Bench(preset, None)
    (lr, steps), sweep = choose_bc(bench, "usb", stages)
    assert (lr, steps) == (3e-4, 200)  # tied with (1e-4, 400): fewer steps first
    assert len(sweep) == 4 and {c[1] for c in bench.calls} == {"validation"}
    assert choose_bc(bench, "usb", {None: stages[1e-4]}) == ((None, preset.bc_steps), {})
