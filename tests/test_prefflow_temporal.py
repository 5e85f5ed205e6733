"""The `prefflow_temporal` ablation: registered with LeRobot, prefflow with a temporally self-attending scorer,
the old `temporal_self_attention` field migrating (config.json) or refused naming the type (flag), and
prefflow-bench's `temporal_sa` variant training it under its unchanged stage key."""

from __future__ import annotations

import json
import logging

import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_prefflow.experiments import pipeline
from lerobot_prefflow.experiments.stages import StageResult
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig, removed_flags_error
from lerobot_prefflow.policies.prefflow_temporal.configuration_prefflow_temporal import PrefflowTemporalConfig
from lerobot_prefflow.policies.prefflow_temporal.modeling_prefflow_temporal import PrefflowTemporalPolicy

from .conftest import ACTION_DIM, make_policy


def make_temporal(base_dir) -> PrefflowTemporalPolicy:
    torch.manual_seed(0)  # as conftest.make_policy seeds the scorer
    return PrefflowTemporalPolicy(PrefflowTemporalConfig(
        base_path=str(base_dir), device="cpu", push_to_hub=False,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}))


def test_the_type_is_registered_and_the_field_left_the_users_config():
    import dataclasses

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    from lerobot_prefflow.policies.prefflow_temporal import processor_prefflow_temporal

    assert PreTrainedConfig.get_choice_class("prefflow_temporal") is PrefflowTemporalConfig
    assert get_policy_class("prefflow_temporal") is PrefflowTemporalPolicy
    assert hasattr(processor_prefflow_temporal, "make_prefflow_temporal_pre_post_processors")
    assert "temporal_self_attention" not in {f.name for f in dataclasses.fields(PrefflowConfig)}
    assert not PrefflowConfig.temporal_self_attention and PrefflowTemporalConfig.temporal_self_attention


def test_its_scorer_self_attends_and_prefflows_does_not(base_dir):
    assert make_temporal(base_dir).scorer.temporal is not None
    assert make_policy(base_dir).scorer.temporal is None


def test_an_old_config_json_loads_as_its_type_and_an_old_flag_names_it(base_dir, tmp_path, caplog):
    policy = make_temporal(base_dir)
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["type"] == "prefflow_temporal" and "temporal_self_attention" not in saved
    old = {**saved, "type": "prefflow", "temporal_self_attention": True}  # as the ablation was saved before
    (tmp_path / "config.json").write_text(json.dumps(old))
    with caplog.at_level(logging.WARNING):
        config = PrefflowConfig.from_pretrained(str(tmp_path))
    assert type(config) is PrefflowTemporalConfig and "prefflow_temporal" in caplog.text
    (tmp_path / "config.json").write_text(json.dumps({**old, "temporal_self_attention": False}))
    assert type(PrefflowConfig.from_pretrained(str(tmp_path))) is PrefflowConfig
    message = removed_flags_error(["--policy.type=prefflow", "--policy.temporal_self_attention=true"])
    assert message is not None and "`--policy.temporal_self_attention` is now the `prefflow_temporal`" in message


def test_the_benchmarks_variant_trains_the_type_under_its_old_key(tmp_path, monkeypatch):
    from types import SimpleNamespace

    seen = {}

    def fake_train(out, dataset_root, steps, batch, policy_args, seed, log_name, threads=None, save_every=None):
        config_path = next(a for a in policy_args if a.startswith("--config_path=")).partition("=")[2]
        seen.update(args=policy_args, config=json.loads(open(config_path).read()))
        ckpt = out / "train" / "checkpoints" / "last" / "pretrained_model"
        ckpt.mkdir(parents=True)
        return ckpt

    def fake_stage(self, name, path, inputs, build):
        seen["inputs"] = inputs
        (tmp_path / "build").mkdir()
        build(tmp_path / "build")
        return StageResult(name, path, "key", False, {})

    monkeypatch.setattr(pipeline, "lerobot_train", fake_train)
    monkeypatch.setattr(pipeline.Benchmark, "_stage", fake_stage)
    monkeypatch.setattr(pipeline, "_last_metrics", lambda log: {})
    bench = pipeline.Benchmark(SimpleNamespace(scorer_steps=2, scorer_batch=2, demo_split="demo", deploy_split="deploy"), tmp_path)
    done = StageResult("x", tmp_path, "k", True, {})
    bench.scorer("usb", done, done, "temporal_sa", 0)
    assert seen["inputs"]["variant"] == {"temporal_self_attention": True}  # the key as before the type existed
    assert seen["config"]["policy"]["type"] == "prefflow_temporal"
    assert not any("temporal_self_attention" in a for a in seen["args"])
