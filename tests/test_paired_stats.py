"""Paired statistics of the Table I run: closed-form McNemar, bootstrap intervals that cover known differences,
and a clear error for results without per-episode outcomes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_prefflow.experiments.paired import (
    MissingOutcomesError,
    compare,
    mean_bootstrap,
    discordant,
    mcnemar_exact,
    outcomes_of,
    paired_bootstrap,
)


def test_mcnemar_exact_matches_the_binomial_tail():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)  # all five discordant pairs one way: 2 * 0.5**5
    assert mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(1, 9) == pytest.approx(2 * (1 + 10) / 2 ** 10)
    assert mcnemar_exact(9, 1) == mcnemar_exact(1, 9)


def _outcomes(rates: dict[int, dict[str, float]], n: int = 50, salt: int = 0) -> dict:
    rng = np.random.default_rng(salt)
    return {s: {t: {300 + i: bool(rng.random() < r) for i in range(n)} for t, r in tasks.items()}
            for s, tasks in rates.items()}


def test_identical_methods_differ_by_zero_with_a_degenerate_interval():
    a = _outcomes({0: {"usb": 0.5, "sata": 0.6}, 1: {"usb": 0.4, "sata": 0.7}})
    res = paired_bootstrap(a, a, ["usb", "sata"], n_boot=200)
    assert res["difference_pp"] == 0 and res["ci_pp"] == [0.0, 0.0]
    assert discordant(a, a, "usb") == (0, 0, 100)


def test_a_method_that_always_succeeds_more_has_an_interval_above_zero():
    ref = {s: {"usb": {i: i % 2 == 0 for i in range(40)}} for s in (0, 1, 2)}  # 50 %
    better = {s: {"usb": {i: (i % 2 == 0) or i % 4 == 1 for i in range(40)}} for s in (0, 1, 2)}  # 75 %
    res = paired_bootstrap(better, ref, ["usb"], n_boot=500)
    assert res["difference_pp"] == pytest.approx(25.0)
    assert 0 < res["ci_pp"][0] < 25 < res["ci_pp"][1]
    b, c, n = discordant(better, ref, "usb")
    assert (b, c, n) == (30, 0, 120) and mcnemar_exact(b, c) < 1e-8


def test_compare_reports_every_method_against_the_reference():
    methods = {"prefflow": _outcomes({0: {"usb": 0.8}}, salt=1), "frozen": _outcomes({0: {"usb": 0.5}}, salt=2)}
    out = compare(methods, "prefflow", ["usb"], n_boot=100)
    assert set(out["methods"]) == {"prefflow", "frozen"} and "vs_reference" not in out["methods"]["prefflow"]
    row = out["methods"]["frozen"]
    assert row["vs_reference"]["difference_pp"] < 0 and math.isfinite(row["mcnemar"]["usb"]["p"])


def test_results_without_per_episode_outcomes_are_refused_with_the_fix():
    run = {"methods": {"frozen": {"usb": {"successes": 30, "episodes": 50, "success_rate": 0.6}}}}
    with pytest.raises(MissingOutcomesError, match="no per-episode outcomes.*Rerun"):
        outcomes_of(run, "frozen", "docs/x/results.json")
    run["methods"]["frozen"]["usb"]["outcomes"] = [[300000, True], [300001, False]]
    assert outcomes_of(run, "frozen") == {"usb": {300000: True, 300001: False}}


def test_episodes_of_different_seeds_cannot_be_paired():
    a = {0: {"usb": {1: True}}}
    b = {0: {"usb": {2: True}}}
    with pytest.raises(ValueError, match="not evaluated on the same seeds"):
        discordant(a, b, "usb")


def test_an_episode_list_every_seed_replays_is_drawn_once_not_once_per_seed():
    # the frozen shipped base: the same 50 episodes and outcomes in each of three training seeds
    one = _outcomes({0: {"usb": 0.6}}, salt=3)
    replayed = {s: one[0] for s in (0, 1, 2)}
    w1 = np.diff(mean_bootstrap(one, ["usb"], n_boot=2000)["ci"])[0]
    w3 = np.diff(mean_bootstrap(replayed, ["usb"], n_boot=2000)["ci"])[0]
    # drawn per seed, three copies would narrow the interval by about √3 (w3 ≈ 0.58 w1), as if 150 trials
    assert w3 == pytest.approx(w1, abs=4.1)  # 2 pp granules (50 episodes): each end may move by one
    # seeds evaluated on different episodes are still resampled apart
    apart = {s: {"usb": {1000 * s + e: ok for e, ok in one[0]["usb"].items()}} for s in (0, 1, 2)}
    assert np.diff(mean_bootstrap(apart, ["usb"], n_boot=2000)["ci"])[0] < 0.75 * w1
