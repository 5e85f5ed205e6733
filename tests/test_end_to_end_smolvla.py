"""The LeRobot commands on a SmolVLA base: lerobot-train trains `smolvla_small` on sim demos and a `prefflow`
scorer over a SmolVLA checkpoint, lerobot-eval deploys that scorer on the simulated insertion env (tiny sizes)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .test_end_to_end import BIN, SIM_CAMERAS, TRAIN_FLAGS, run


@pytest.fixture(scope="module")
def smolvla_base(tmp_path_factory) -> Path:
    from lerobot_prefflow.policies.smolvla_small.checkpoint import write_smolvla_small_checkpoint
    from lerobot_prefflow.sim.configuration import ACTION_DIM, STATE_DIM

    return write_smolvla_small_checkpoint(tmp_path_factory.mktemp("smolvla") / "base", SIM_CAMERAS, STATE_DIM,
                                          ACTION_DIM)


def test_prefflow_trains_over_smolvla_and_deploys_on_the_sim(smolvla_base, tmp_path):
    from lerobot_prefflow.data.synthetic import write_synthetic_pairs_dataset
    from lerobot_prefflow.sim.configuration import ACTION_DIM, STATE_DIM

    write_synthetic_pairs_dataset(tmp_path / "pairs", camera_keys=tuple(SIM_CAMERAS), episodes=2,
                                  frames_per_episode=6, state_dim=STATE_DIM, action_dim=ACTION_DIM)
    run([str(BIN / "lerobot-train"), "--policy.type=prefflow", f"--policy.base_path={smolvla_base}",
         "--dataset.repo_id=local/pairs", f"--dataset.root={tmp_path / 'pairs'}", f"--output_dir={tmp_path / 'out'}",
         "--steps=2", "--save_freq=2", "--batch_size=4", *TRAIN_FLAGS], cwd=tmp_path)
    scorer = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((scorer / "config.json").read_text())
    assert config["type"] == "prefflow" and config["base_path"] == str(smolvla_base)
    run([str(BIN / "lerobot-eval"), f"--policy.path={scorer}", "--policy.device=cpu",
         "--env.type=prefflow_insertion", "--env.task=usb", "--env.episode_length=10", "--eval.n_episodes=1",
         "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}"], cwd=tmp_path)
    overall = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0


def test_lerobot_train_trains_smolvla_small_into_a_prefflow_base(tmp_path):
    from lerobot_prefflow.rollout.recording import record_demos

    from .conftest import make_policy

    record_demos("usb", 1, tmp_path / "demos", repo_id="local/demos_usb")
    run([str(BIN / "lerobot-train"), "--policy.type=smolvla_small", "--dataset.repo_id=local/demos_usb",
         f"--dataset.root={tmp_path / 'demos'}", f"--output_dir={tmp_path / 'out'}", "--steps=2", "--save_freq=2",
         "--batch_size=4", *TRAIN_FLAGS], cwd=tmp_path)
    ckpt = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((ckpt / "config.json").read_text())["type"] == "smolvla_small"
    steps = json.loads((ckpt / "policy_preprocessor.json").read_text())["steps"]
    tokenizer = next(s for s in steps if s["registry_name"] == "smolvla_small_tokenizer_processor")
    # no machine path recorded: LeRobot 0.7 saves the tokenizer inside the checkpoint (`tokenizer/`), and our step
    # rebuilds it from code on load anyway
    assert tokenizer["config"].get("tokenizer_name") in (None, "tokenizer")
    assert not (ckpt / "tokenizer").exists() or (ckpt / "tokenizer" / "tokenizer_config.json").is_file()
    policy = make_policy(ckpt)
    assert type(policy.backbone).__name__ == "SmolVLABackbone" and policy.backbone.action_dim == 4
