"""K (the scored window) comes from the scorer config the benchmark trains with, and at the default K = 10 the
stages that read it keep the keys they had when K was typed in (so no cached pairs or critic rebuilds)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np

from lerobot_prefflow.data.schema import ROLE_ANCHOR, ROLE_PAIR
from lerobot_prefflow.experiments import pipeline
from lerobot_prefflow.experiments.stages import StageResult, stage_key

PRESET = SimpleNamespace(demo_split="demo", deploy_split="deploy", scorer_steps=2, scorer_batch=2)


def recording_bench(tmp_path, monkeypatch) -> tuple[pipeline.Benchmark, dict]:
    seen: dict = {}

    def fake_stage(self, name, path, inputs, build):
        seen[name] = inputs
        return StageResult(name, path, stage_key(inputs), True, {})

    monkeypatch.setattr(pipeline.Benchmark, "_stage", fake_stage)
    return pipeline.Benchmark(PRESET, tmp_path), seen


def test_k_is_the_scorer_configs(tmp_path, monkeypatch):
    bench, _ = recording_bench(tmp_path, monkeypatch)
    assert bench.scored_steps == json.loads(pipeline.SCORER_CONFIG.read_text())["policy"]["scored_steps"] == 10


def test_the_pairs_key_is_unchanged_at_the_default_k(tmp_path, monkeypatch):
    bench, seen = recording_bench(tmp_path, monkeypatch)
    stage = {n: StageResult(n, tmp_path / n, f"{n}-key", True, {}) for n in ("base", "takeovers", "demos")}
    result = bench.pairs("usb", stage["base"], stage["takeovers"], stage["demos"])
    assert seen["pairs:usb"] == {"base": "base-key", "takeovers": "takeovers-key", "demos": "demos-key", "k": 10}
    # the hash as the typed-in K gave it: json.dumps of the same dict, sort_keys
    assert result.key == stage_key({"base": "base-key", "takeovers": "takeovers-key", "demos": "demos-key", "k": 10})


def test_pairs_and_the_critic_are_built_with_the_configs_k(tmp_path, monkeypatch):
    bench, _ = recording_bench(tmp_path, monkeypatch)
    monkeypatch.setattr(pipeline.Benchmark, "scored_steps", property(lambda self: 7))
    commands, outcome_k = [], []

    def run_stage_now(self, name, path, inputs, build):
        (tmp_path / name).mkdir()
        build(tmp_path / name)
        return StageResult(name, path, "key", False, {})

    monkeypatch.setattr(pipeline.Benchmark, "_stage", run_stage_now)
    monkeypatch.setattr(pipeline, "run_script", lambda cmd, log, extra_env=None: commands.append(cmd))
    monkeypatch.setattr(pipeline, "_pairs_counts", lambda root: {})
    done = StageResult("x", tmp_path, "k", True, {})
    bench.pairs("usb", done, done, done)
    assert "--scored_steps=7" in commands[0]

    import lerobot_prefflow.experiments.datasets as datasets

    monkeypatch.setattr(pipeline.Benchmark, "rollouts", lambda self, task, base: [(done, [0])])
    monkeypatch.setattr(datasets, "outcome_dataset",
                        lambda sources, out, scored_steps: outcome_k.append(scored_steps) or {})
    monkeypatch.setattr(pipeline, "lerobot_train", lambda out, *a, **kw: out / "ckpt")
    bench.qgf("usb", done, done, 0)
    assert outcome_k == [7]


def test_the_parquet_inspection_reads_the_schemas_roles(tmp_path):
    import pandas as pd

    from lerobot_prefflow.data.schema import ROLE, SOURCE_EPISODE
    from lerobot_prefflow.experiments.stage_files import episodes_for_data_size, pair_episode_table

    (tmp_path / "data").mkdir()
    pd.DataFrame({"episode_index": [0, 0, 1, 2], ROLE: [np.array([ROLE_PAIR])] * 2 + [np.array([ROLE_PAIR]),
                                                                                         np.array([ROLE_ANCHOR])],
                  SOURCE_EPISODE: [np.array([0])] * 2 + [np.array([5]), np.array([0])]}
                 ).to_parquet(tmp_path / "data" / "file-000.parquet")
    assert pair_episode_table(tmp_path) == {0: (ROLE_PAIR, 0), 1: (ROLE_PAIR, 5), 2: (ROLE_ANCHOR, 0)}
    assert episodes_for_data_size(tmp_path, 1) == [0, 2]  # the first takeover episode's pairs, every anchor
