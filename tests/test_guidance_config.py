"""`PrefflowConfig.guidance` (a nested `GuidanceConfig`): the `--policy.guidance.<name>` flags, each choice checked
once, an older config.json's flat guidance fields migrated, and old flat flags refused naming the new ones."""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
import typing

import draccus
import pytest

from lerobot_prefflow.guidance_config import FLAT_FIELDS, GuidanceConfig, renamed_flags_error
from lerobot_prefflow.guidance_schedule import SCHEDULES, GuidanceSchedule, ScheduleKind
from lerobot_prefflow.policies.prefflow import configuration_prefflow
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig


@pytest.fixture
def checkpoint(tmp_path):
    """A config.json as a trained scorer's checkpoint holds it."""
    PrefflowConfig(base_path="/data/base", device="cpu")._save_pretrained(tmp_path)
    return tmp_path


def flatten(folder, **flat) -> None:
    """Rewrite `folder/config.json` as an older PrefflowConfig saved it: the guidance fields flat."""
    raw = json.loads((folder / "config.json").read_text())
    guidance = raw.pop("guidance")
    old = {old: guidance[new] for old, new in FLAT_FIELDS.items()}
    (folder / "config.json").write_text(json.dumps({**raw, **old, **flat}))


def test_lerobot_train_parses_the_nested_flags():
    import lerobot_policy_prefflow  # noqa: F401  (registers --policy.type=prefflow, as LeRobot's discovery does)
    from lerobot.configs.train import TrainPipelineConfig

    cfg = draccus.parse(TrainPipelineConfig, args=[
        "--policy.type=prefflow", "--dataset.repo_id=local/pairs", "--policy.guidance.weight=2",
        "--policy.guidance.schedule=last", "--policy.guidance.last_steps=3", "--policy.guidance.dims=[0,3]",
        "--policy.guidance.max_norm=0.5"])
    assert cfg.policy.guidance == GuidanceConfig(weight=2.0, schedule="last", last_steps=3, dims=[0, 3], max_norm=0.5)


def test_a_checkpoint_saves_the_nested_form_and_takes_nested_overrides(checkpoint):
    from lerobot.configs.policies import PreTrainedConfig

    assert json.loads((checkpoint / "config.json").read_text())["guidance"] == {
        "weight": 1.0, "schedule": "constant", "last_steps": 1, "step_weights": None, "normalize": False,
        "gradient": "clean_estimate", "max_norm": None, "dims": None, "compile": False}
    cfg = PreTrainedConfig.from_pretrained(checkpoint, cli_overrides=["--guidance.weight=4",
                                                                      "--guidance.normalize=true"])
    assert (cfg.guidance.weight, cfg.guidance.normalize, cfg.guidance.schedule) == (4.0, True, "constant")


def test_schedule_names_are_defined_once():
    assert typing.get_type_hints(GuidanceConfig)["schedule"] is ScheduleKind
    assert SCHEDULES == typing.get_args(ScheduleKind) == ("constant", "ramp", "last", "custom", "posthoc")


def test_an_invalid_schedule_names_the_valid_ones(checkpoint, capsys):
    from lerobot.configs.policies import PreTrainedConfig

    with pytest.raises(ValueError, match="unknown|Unknown") as err:
        GuidanceConfig(schedule="cosine")
    assert "constant, ramp, last, custom, posthoc" in str(err.value)
    with pytest.raises(SystemExit):  # on the command line draccus checks the Literal itself
        PreTrainedConfig.from_pretrained(checkpoint, cli_overrides=["--guidance.schedule=cosine"])
    assert "invalid choice: 'cosine'" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"`guidance\.step_weights` has 2 weights but the sampler takes 3"):
        PrefflowConfig(guidance=GuidanceConfig(schedule="custom", step_weights=[1.0, 1.0]), num_inference_steps=3)
    assert GuidanceConfig(schedule="last", last_steps=2).schedule_spec() == GuidanceSchedule("last", 2)


def test_an_older_flat_config_json_migrates_with_one_warning(checkpoint, monkeypatch, caplog):
    monkeypatch.setattr(configuration_prefflow, "_warned_removed", set())
    PrefflowConfig(base_path="/data/base", device="cpu", guidance=GuidanceConfig(
        weight=2.5, schedule="last", last_steps=3, max_norm=0.5, dims=[0, 1]))._save_pretrained(checkpoint)
    flatten(checkpoint)
    with caplog.at_level(logging.WARNING):
        cfg = PrefflowConfig.from_pretrained(checkpoint)
        again = PrefflowConfig.from_pretrained(checkpoint)
    expected = GuidanceConfig(weight=2.5, schedule="last", last_steps=3, max_norm=0.5, dims=[0, 1])
    assert cfg.guidance == again.guidance == expected and cfg.pretrained_path == checkpoint
    warnings = [r.message for r in caplog.records if "flat guidance fields" in r.message]
    assert len(warnings) == 1 and "guidance_weight → guidance.weight" in warnings[0]
    over = PrefflowConfig.from_pretrained(checkpoint, cli_overrides=["--guidance.weight=4"])
    assert over.guidance.weight == 4.0 and over.guidance.last_steps == 3  # the flag wins over the old file


def test_prefflow_tune_writes_the_nested_form_into_an_older_checkpoint(checkpoint):
    from lerobot_prefflow.tuning import Candidate, write_choice

    flatten(checkpoint, max_guidance_norm=0.5)
    write_choice(checkpoint, Candidate(2.0, GuidanceSchedule("last", 3)), {"choice": "λ=2 last:3"})
    raw = json.loads((checkpoint / "config.json").read_text())
    assert not set(raw) & set(FLAT_FIELDS)  # none left stale beside the nested ones
    assert raw["guidance"] == dataclasses.asdict(GuidanceConfig(weight=2.0, schedule="last", last_steps=3,
                                                                max_norm=0.5))
    assert PrefflowConfig.from_pretrained(checkpoint).guidance.weight == 2.0


def test_old_flat_flags_are_refused_naming_the_new_ones():
    from lerobot_prefflow.rollout.policy import cli_overrides

    message = renamed_flags_error(["--policy.path=x", "--policy.guidance_weight=2", "--policy.max_guidance_norm",
                                   "0.5", "--policy.guidance.schedule=ramp"])
    assert message == ("prefflow: the guidance flags moved into `--policy.guidance.*`: `--policy.guidance_weight` is "
                       "now `--policy.guidance.weight`; `--policy.max_guidance_norm` is now "
                       "`--policy.guidance.max_norm` (docs/flags.md).")
    assert renamed_flags_error(["--policy.guidance.weight=2", "--guidance_weight=2"]) is None
    with pytest.raises(ValueError, match=r"`--guided_dims` is now `--guidance\.dims`"):
        cli_overrides({"guided_dims": [0, 1]})
    assert cli_overrides({"guidance.dims": [0, 1], "guidance.max_norm": None}) == [
        "--guidance.dims=[0, 1]", "--guidance.max_norm=null"]


def test_every_lerobot_command_refuses_an_old_flag_before_parsing():
    """LeRobot's plugin discovery imports `lerobot_policy_prefflow` in every lerobot-* command, before draccus
    parses: there an old flag ends the command with the new flag's name (draccus alone: "unrecognized")."""
    code = "import sys; sys.argv = ['lerobot-eval', '--policy.compile_guidance=true']; import lerobot_policy_prefflow"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "`--policy.compile_guidance` is now `--policy.guidance.compile`" in proc.stderr


def test_docs_flags_lists_every_flag_in_one_table():
    import re
    from pathlib import Path

    from lerobot.configs.policies import PreTrainedConfig

    doc = (Path(__file__).resolve().parents[1] / "docs" / "flags.md").read_text()
    table = doc[:doc.index("## Renamed flags")]
    rows = set(re.findall(r"^\| `([a-z_.]+)` \|", table, re.MULTILINE))
    inherited = {f.name for f in dataclasses.fields(PreTrainedConfig)}
    own = {f.name for f in dataclasses.fields(PrefflowConfig)} - inherited - {"guidance"}
    assert rows == own | {f"guidance.{f.name}" for f in dataclasses.fields(GuidanceConfig)}
