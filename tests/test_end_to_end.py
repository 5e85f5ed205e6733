"""The real console scripts, in subprocesses, as a user runs them: LeRobot's plugin discovery must find prefflow.

lerobot-train trains `pi05_small` on simulated expert demos and a `prefflow` scorer on a pairs dataset;
lerobot-eval deploys the trained scorer on the simulated insertion env.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

SIM_CAMERAS = ["observation.images.wrist", "observation.images.front", "observation.images.side"]
BIN = Path(sys.executable).parent


def run(cmd: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(cwd / "lerobot_home"), MUJOCO_GL="egl",
               WANDB_MODE="disabled")
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{cmd[0]} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc


TRAIN_FLAGS = ["--policy.device=cpu", "--policy.push_to_hub=false", "--trackio.enable=false", "--num_workers=0",
               "--log_freq=1"]


@pytest.fixture(scope="module")
def sim_base(tmp_path_factory) -> Path:
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint
    from lerobot_prefflow.sim.configuration import ACTION_DIM, STATE_DIM

    return write_pi05_small_checkpoint(tmp_path_factory.mktemp("simbase") / "base", SIM_CAMERAS, STATE_DIM,
                                       ACTION_DIM)


@pytest.fixture(scope="module")
def trained_scorer(tmp_path_factory, sim_base) -> Path:
    from lerobot_prefflow.data.synthetic import write_synthetic_pairs_dataset
    from lerobot_prefflow.sim.configuration import ACTION_DIM, STATE_DIM

    work = tmp_path_factory.mktemp("train")
    write_synthetic_pairs_dataset(work / "pairs", camera_keys=tuple(SIM_CAMERAS), episodes=4, frames_per_episode=6,
                                  state_dim=STATE_DIM, action_dim=ACTION_DIM)
    run([str(BIN / "lerobot-train"), "--policy.type=prefflow", f"--policy.base_path={sim_base}",
         "--dataset.repo_id=local/pairs", f"--dataset.root={work / 'pairs'}", f"--output_dir={work / 'out'}",
         "--steps=3", "--save_freq=3", "--batch_size=8", *TRAIN_FLAGS], cwd=work)
    return work / "out" / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_writes_a_scorer_only_checkpoint(trained_scorer, sim_base):
    files = {p.name for p in trained_scorer.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json",
            "train_config.json"} <= files
    with safe_open(str(trained_scorer / "model.safetensors"), "pt") as fh:
        assert all(k.startswith("scorer.") for k in fh.keys())
    config = json.loads((trained_scorer / "config.json").read_text())
    assert config["type"] == "prefflow" and config["base_path"] == str(sim_base)
    steps = json.loads((trained_scorer.parent / "training_state" / "training_step.json").read_text())
    assert steps["step"] == 3


def test_trained_checkpoint_reloads_and_samples(trained_scorer):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

    from .conftest import raw_batch

    policy = PrefflowPolicy.from_pretrained(trained_scorer)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(trained_scorer))
    from lerobot_prefflow.sim.configuration import STATE_DIM

    raw = raw_batch(2)
    raw["observation.images.side"] = torch.rand(2, 3, 64, 64)
    raw["observation.state"] = raw["observation.state"][:, :STATE_DIM]  # the sim's schema (the base's)
    with torch.inference_mode():
        action = post(policy.select_action(pre(raw)))
    assert action.shape == (2, 4) and torch.isfinite(action).all()
    assert len(policy._action_queue) == policy.config.n_action_steps - 1


def test_lerobot_eval_deploys_the_scorer_on_the_sim(trained_scorer, tmp_path):
    run([str(BIN / "lerobot-eval"), f"--policy.path={trained_scorer}", "--policy.device=cpu",
         "--env.type=prefflow_insertion", "--env.task=usb", "--env.episode_length=20", "--eval.n_episodes=2",
         "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}"], cwd=tmp_path)
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0


def test_lerobot_train_trains_pi05_small_on_sim_demos(tmp_path):
    from lerobot_prefflow.rollout.recording import record_demos

    record_demos("usb", 2, tmp_path / "demos", repo_id="local/demos_usb")
    run([str(BIN / "lerobot-train"), "--policy.type=pi05_small", "--dataset.repo_id=local/demos_usb",
         f"--dataset.root={tmp_path / 'demos'}", f"--output_dir={tmp_path / 'out'}", "--steps=2", "--save_freq=2",
         "--batch_size=4", *TRAIN_FLAGS], cwd=tmp_path)
    ckpt = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "pi05_small"
    pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
    assert "pi05_small_tokenizer_processor" in {s.get("registry_name") for s in pre["steps"]}
    # the trained checkpoint is a valid prefflow base
    from .conftest import make_policy

    assert make_policy(ckpt).backbone.action_dim == 4
    shutil.rmtree(tmp_path / "out")


@pytest.mark.parametrize("mode", ["pi05", "base", "guided", "rerank"])
def test_batched_evaluation_reproduces_one_episode_at_a_time(trained_scorer, sim_base, mode):
    """A wave of episodes in one batched policy call gives each episode the actions it gets alone."""
    import numpy as np

    from lerobot_prefflow.rollout.episodes import run_episode_wave, run_takeover_episode
    from lerobot_prefflow.rollout.evaluation import evaluate_batched
    from lerobot_prefflow.rollout.gate import GateConfig
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim import make_env

    length, seeds = 12, [3, 7, 11]
    # "pi05": LeRobot's own PI05Policy, as the frozen base is deployed
    overrides = {} if mode == "pi05" else {"inference_mode": mode, "guidance.weight": 1.0}
    adapter = LeRobotPolicyAdapter(sim_base if mode == "pi05" else trained_scorer,
                                   env_config_for("usb", "deploy", 64, length), overrides=overrides)
    envs = [make_env("usb", "deploy", 64, length) for _ in range(2)]
    try:
        alone = {}
        for seed in seeds:
            actions = []
            original_act = adapter.act

            def act(obs, task, actions=actions):
                actions.append(original_act(obs, task))
                return actions[-1]

            adapter.act = act
            try:
                run_takeover_episode(envs[0], adapter, seed, GateConfig(max_takeovers=0))
            finally:
                adapter.act = original_act
            alone[seed] = np.stack(actions)
        batched: dict[int, list] = {s: [] for s in seeds}
        stats = run_episode_wave(envs, adapter, seeds[:2], on_action=lambda s, a: batched[s].append(a))
        stats += run_episode_wave(envs, adapter, seeds[2:], on_action=lambda s, a: batched[s].append(a))
        result = evaluate_batched(adapter, "usb", seeds, envs)
    finally:
        for env in envs:
            env.close()
    assert [s.seed for s in stats] == seeds
    assert not np.allclose(alone[seeds[0]], alone[seeds[1]], atol=1e-3)  # the comparison is not vacuous
    assert all(s.steps == length for s in stats)  # a random scorer on a random base never inserts in 12 steps
    for seed in seeds:
        assert np.stack(batched[seed]).shape == alone[seed].shape == (length, 4)
        np.testing.assert_allclose(np.stack(batched[seed]), alone[seed], atol=1e-4)
    assert result["episodes"] == 3 and result["seeds"] == seeds and result["batch_size"] == 2
    assert result["success_rate"] == 0.0
