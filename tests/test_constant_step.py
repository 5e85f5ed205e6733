"""The constant correction as a postprocessor step (`prefflow_action_offset`, policies/action_offset.py): what it
adds, its round trip through a saved pipeline, a checkpoint that lerobot-eval loads giving the in-process
`ConstantCorrection`'s actions, its errors, and how the Meta-World benchmark deploys it (CPU, offline)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_prefflow.experiments.controls import ConstantCorrection, run_controls
from lerobot_prefflow.experiments.stages import StageResult
from lerobot_prefflow.policies.action_offset import (
    ACTION_OFFSET_STEP,
    POSTPROCESSOR_FILE,
    ActionOffsetProcessorStep,
    insert_action_offset,
    write_constant_correction_checkpoint,
)

from .conftest import ACTION_DIM, make_policy, raw_batch
from .test_bench_cells import FakeBench

PAIRS_REPO = "local/prefflow_pairs_synthetic"  # write_synthetic_pairs_dataset's
OFFSET = [0.1, -0.2, 0.05, 0.3]


def _pipeline(steps):
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

    return PolicyProcessorPipeline(steps=steps, name="policy_postprocessor", to_transition=policy_action_to_transition,
                                   to_output=transition_to_policy_action)


def _load_pipeline(folder: Path):
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

    return PolicyProcessorPipeline.from_pretrained(folder, config_filename=POSTPROCESSOR_FILE,
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)


def test_the_step_adds_scale_times_offset_and_round_trips_through_a_saved_pipeline(tmp_path):
    step = ActionOffsetProcessorStep(offset=OFFSET, scale=1.5)
    action = torch.randn(3, ACTION_DIM, generator=torch.Generator().manual_seed(0))
    pipeline = _pipeline([step])
    assert torch.equal(pipeline(action), action + 1.5 * torch.tensor(OFFSET))
    pipeline.save_pretrained(tmp_path, config_filename=POSTPROCESSOR_FILE)
    saved = json.loads((tmp_path / POSTPROCESSOR_FILE).read_text())
    assert saved["steps"] == [{"registry_name": ACTION_OFFSET_STEP, "config": {"offset": OFFSET, "scale": 1.5}}]
    assert sorted(p.name for p in tmp_path.iterdir()) == [POSTPROCESSOR_FILE]  # all of it is JSON, no state file
    (loaded,) = _load_pipeline(tmp_path).steps
    assert isinstance(loaded, ActionOffsetProcessorStep) and (loaded.offset, loaded.scale) == (OFFSET, 1.5)
    assert torch.equal(_pipeline([loaded])(action), pipeline(action))


def test_before_the_unnormaliser_it_shifts_the_normalised_action(processors):
    """In prefflow's own postprocessor the step goes before the first unnormaliser: the offset is added in the base's
    normalised action units, as `ConstantCorrection` adds it to the chunk before the postprocessor runs."""
    from lerobot.processor import UnnormalizerProcessorStep

    _, post = processors
    names = [type(s).__name__ for s in post.steps]
    shifted = _pipeline(list(post.steps))
    index = insert_action_offset(shifted, ActionOffsetProcessorStep(offset=OFFSET, scale=2.0))
    assert index == next(i for i, s in enumerate(post.steps) if isinstance(s, UnnormalizerProcessorStep))
    assert [type(s).__name__ for s in shifted.steps] == names[:index] + ["ActionOffsetProcessorStep"] + names[index:]
    action = torch.rand(5, ACTION_DIM, generator=torch.Generator().manual_seed(1)) * 2 - 1
    assert torch.equal(shifted(action), post(action + 2.0 * torch.tensor(OFFSET)))
    assert not torch.allclose(shifted(action), post(action) + 2.0 * torch.tensor(OFFSET))  # not in robot units
    with pytest.raises(ValueError, match="already adds an action offset"):
        insert_action_offset(shifted, ActionOffsetProcessorStep(offset=OFFSET))
    with pytest.raises(ValueError, match="no unnormaliser step"):
        insert_action_offset(_pipeline([]), ActionOffsetProcessorStep(offset=OFFSET))


@pytest.fixture
def scorer_dir(base_dir, processors, tmp_path) -> Path:
    """A prefflow checkpoint as lerobot-train saves one: config, scorer weights, both processors."""
    folder = tmp_path / "scorer"
    make_policy(base_dir).save_pretrained(folder)
    for pipeline in processors:
        pipeline.save_pretrained(folder)
    assert (folder / POSTPROCESSOR_FILE).is_file()
    return folder


def _eval_style_load(path: Path, pairs_dir: Path, overrides: tuple[str, ...] = ()):
    """What lerobot-eval does with `--policy.path=<path>`: the config, make_policy, the saved processors."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy as lerobot_make_policy
    from lerobot.policies.factory import make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(path), cli_overrides=list(overrides))
    cfg.pretrained_path = Path(path)
    cfg.device = "cpu"
    policy = lerobot_make_policy(cfg, ds_meta=LeRobotDatasetMetadata(PAIRS_REPO, root=pairs_dir))
    policy.eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=cfg.pretrained_path, preprocessor_overrides={
        "device_processor": {"device": "cpu"}, "rename_observations_processor": {"rename_map": {}}})
    return policy, pre, post


def _env_actions(policy, pre, post, steps: int) -> torch.Tensor:
    """`steps` actions as lerobot-eval's rollout computes them, on one observation, from one noise seed."""
    batch = pre(raw_batch())
    torch.manual_seed(3)
    with torch.inference_mode():
        return torch.stack([post(policy.select_action(batch)) for _ in range(steps)])


def test_a_written_checkpoint_loads_as_lerobot_eval_loads_it_and_acts_as_the_wrapper(scorer_dir, pairs_dir,
                                                                                     tmp_path):
    out = write_constant_correction_checkpoint(scorer_dir, tmp_path / "constant", OFFSET, 1.5)
    assert out == tmp_path / "constant" and not list(tmp_path.glob(".constant.*"))
    source_steps = json.loads((scorer_dir / POSTPROCESSOR_FILE).read_text())["steps"]
    steps = json.loads((out / POSTPROCESSOR_FILE).read_text())["steps"]
    assert steps[0] == {"registry_name": ACTION_OFFSET_STEP, "config": {"offset": OFFSET, "scale": 1.5}}
    assert [s["registry_name"] for s in steps[1:]] == [s["registry_name"] for s in source_steps]
    assert source_steps[0]["registry_name"] == "unnormalizer_processor"  # the overridable no-op, then the base's
    # the stateful steps' files are named by their new index; none of the old ones is left behind
    written = {s["state_file"] for s in steps if "state_file" in s}
    assert written and all(f"_step_{i}_" in s["state_file"] for i, s in enumerate(steps) if "state_file" in s)
    assert {p.name for p in out.glob("policy_postprocessor_*")} == written
    assert json.loads((out / "config.json").read_text())["inference_mode"] == "base"
    assert json.loads((scorer_dir / "config.json").read_text())["inference_mode"] == "guided"  # the source unchanged

    policy, pre, post = _eval_style_load(out, pairs_dir)
    assert policy.config.inference_mode == "base"
    steps_run = policy.config.n_action_steps + 2  # into the second chunk
    got = _env_actions(policy, pre, post, steps_run)
    # The insertion benchmark's way: the scorer's checkpoint with inference_mode=base, wrapped in this process.
    plain, plain_pre, plain_post = _eval_style_load(scorer_dir, pairs_dir, ("--inference_mode=base",))
    wrapped = _env_actions(ConstantCorrection(plain, OFFSET, 1.5), plain_pre, plain_post, steps_run)
    assert got.shape == (steps_run, 4, ACTION_DIM)
    torch.testing.assert_close(got, wrapped, rtol=0, atol=1e-6)
    frozen = _env_actions(plain, plain_pre, plain_post, steps_run)
    assert (got - frozen).abs().min() > 1e-4  # the offset moved every action of every episode


def test_a_bad_offset_is_refused_with_the_fix(scorer_dir, tmp_path):
    with pytest.raises(ValueError, match="has 2 values but .* acts in 4 dims; give one offset per action dim"):
        write_constant_correction_checkpoint(scorer_dir, tmp_path / "c", [0.1, 0.2])
    assert not (tmp_path / "c").exists()
    step = ActionOffsetProcessorStep(offset=[0.1, 0.2, 0.3], scale=1.0)
    with pytest.raises(ValueError, match=r"has 3 values but the policy's actions have 4 dims\. Give one offset per "
                                         r"action dim: write the checkpoint again with `write_constant_correction"):
        _pipeline([step])(torch.zeros(2, 4))
    for bad in ({"offset": []}, {"offset": [0.1, float("nan")]}, {"offset": "0.1"}, {"offset": [True]},
                {"offset": [0.1], "scale": float("inf")}, {"offset": [0.1], "scale": None}):
        with pytest.raises(ValueError, match="prefflow: the action offset"):
            ActionOffsetProcessorStep(**bad)
    # A checkpoint whose saved offset was edited to the wrong length fails on the first action, naming the step.
    out = write_constant_correction_checkpoint(scorer_dir, tmp_path / "c", OFFSET)
    config = json.loads((out / POSTPROCESSOR_FILE).read_text())
    config["steps"][0]["config"]["offset"] = OFFSET[:3]
    (out / POSTPROCESSOR_FILE).write_text(json.dumps(config))
    with pytest.raises(ValueError, match=f"`{ACTION_OFFSET_STEP}` in {POSTPROCESSOR_FILE}"):
        _load_pipeline(out)(torch.zeros(1, 4))
    with pytest.raises(FileNotFoundError, match="pass a checkpoint folder"):
        write_constant_correction_checkpoint(tmp_path, tmp_path / "d", OFFSET)


def test_an_interrupted_write_leaves_no_checkpoint_and_a_rewrite_replaces_it(scorer_dir, tmp_path, monkeypatch):
    from lerobot.processor.pipeline import DataProcessorPipeline

    out = write_constant_correction_checkpoint(scorer_dir, tmp_path / "c", OFFSET, 0.5)

    def crash(*args, **kwargs):
        raise OSError("disk went away")

    with monkeypatch.context() as patch:  # the last file of the checkpoint fails
        patch.setattr(DataProcessorPipeline, "save_pretrained", crash)
        with pytest.raises(OSError, match="disk went away"):
            write_constant_correction_checkpoint(scorer_dir, tmp_path / "new", OFFSET)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c", "scorer"]  # no half-written one, no partial left
    write_constant_correction_checkpoint(scorer_dir, out, OFFSET, 2.0)
    assert json.loads((out / POSTPROCESSOR_FILE).read_text())["steps"][0]["config"]["scale"] == 2.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c", "scorer"]


def test_lerobot_plugin_discovery_registers_the_step():
    script = """
from lerobot.processor import ProcessorStepRegistry
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
print(ProcessorStepRegistry.get("prefflow_action_offset").__name__)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-1] == "ActionOffsetProcessorStep"


# ---------------------------------------------------------------- the Meta-World benchmark's constant row

def test_meta_world_deploys_the_constant_as_a_checkpoint_and_runs_no_shuffled_context(scorer_dir, tmp_path):
    from lerobot_prefflow.experiments.metaworld_pipeline import (
        MetaworldBenchmark,
        deployed_checkpoint,
        lerobot_eval_command,
    )
    from lerobot_prefflow.experiments.pipeline import Benchmark
    from lerobot_prefflow.experiments.presets import PRESETS

    p = PRESETS["metaworld"]
    assert p.controls and MetaworldBenchmark.supported_controls == ("constant",)
    assert Benchmark.supported_controls == ("constant", "shuffled_context")  # the insertion benchmark: both
    assert deployed_checkpoint(scorer_dir, {"guidance.weight": 1.0}, tmp_path) == (scorer_dir, {"guidance.weight": 1.0})
    overrides = {"inference_mode": "base", "action_offset": OFFSET, "action_offset_scale": 2.0}
    model, flags = deployed_checkpoint(scorer_dir, overrides, tmp_path)
    assert model == tmp_path / "model" and flags == {"inference_mode": "base"}
    assert json.loads((model / POSTPROCESSOR_FILE).read_text())["steps"][0]["config"] == {"offset": OFFSET,
                                                                                          "scale": 2.0}
    cmd = lerobot_eval_command(model, "reach-v3", p, 200_000, 1, 1, tmp_path / "eval", flags)
    assert f"--policy.path={model.resolve()}" in cmd and "--policy.inference_mode=base" in cmd
    assert not [a for a in cmd if "offset" in a]
    with pytest.raises(ValueError, match="shuffle_context: .* the shuffled context is not run on Meta-World"):
        lerobot_eval_command(scorer_dir, "reach-v3", p, 200_000, 1, 1, tmp_path / "eval", {"shuffle_context": True})


class FakeMetaworldBench(FakeBench):
    supported_controls = ("constant",)  # MetaworldBenchmark's


def test_meta_world_chooses_the_constants_scale_on_validation_and_reports_only_it(scorer_dir, pairs_dir, tmp_path):
    from lerobot_prefflow.experiments.presets import PRESETS

    scorer = StageResult("scorer", tmp_path / "stage", "s", True, {})
    (tmp_path / "stage").mkdir()
    (tmp_path / "stage" / "model").symlink_to(scorer_dir)
    (tmp_path / "pairs").mkdir()
    (tmp_path / "pairs" / "dataset").symlink_to(pairs_dir)
    pairs = StageResult("pairs", tmp_path / "pairs", "p", True, {})
    bench = FakeMetaworldBench(PRESETS["metaworld"], {0.5: 0.2, 1.0: 0.1, 2.0: 0.2})
    reported, out = [], {}
    run_controls(bench, "reach-v3", scorer, pairs, 1.0, lambda *a: reported.append(a), out)
    assert [(c[0], c[1]) for c in bench.calls] == [("constant_val", "validation")] * 3
    assert out["constant_correction"]["scale"] == 0.5  # the best, the smaller of a tie
    ((key, model, overrides, label),) = reported  # no shuffled-context row
    assert (key, model, label) == ("constant", scorer, "constant")
    assert overrides == {"inference_mode": "base", "action_offset": out["constant_correction"]["offset"],
                         "action_offset_scale": 0.5}
