"""Shared fixtures: a small pi05 base written with LeRobot's own classes, and tiny pairs datasets."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

import lerobot_policy_prefflow  # noqa: E402,F401  (registers the plugin as LeRobot's discovery would)

CAMERAS = ["observation.images.wrist", "observation.images.front"]
STATE_DIM = 10  # the sim's state (lerobot_prefflow.sim.configuration.STATE_DIM)
ACTION_DIM = 4


@pytest.fixture(scope="session")
def base_dir(tmp_path_factory) -> Path:
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    return write_pi05_small_checkpoint(tmp_path_factory.mktemp("base") / "pi05_small", CAMERAS, STATE_DIM, ACTION_DIM)


@pytest.fixture(scope="session")
def other_base_dir(tmp_path_factory) -> Path:
    """Same architecture, different weights (another seed)."""
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    return write_pi05_small_checkpoint(
        tmp_path_factory.mktemp("base_other") / "pi05_small", CAMERAS, STATE_DIM, ACTION_DIM, seed=1
    )


@pytest.fixture(scope="session")
def pairs_dir(tmp_path_factory) -> Path:
    from lerobot_prefflow.data.synthetic import write_synthetic_pairs_dataset

    root = tmp_path_factory.mktemp("pairs") / "pairs"
    write_synthetic_pairs_dataset(root, camera_keys=tuple(CAMERAS), state_dim=STATE_DIM, action_dim=ACTION_DIM)
    return root


def make_policy(base_dir: Path, **overrides):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

    torch.manual_seed(0)
    config = PrefflowConfig(
        base_path=None if base_dir is None else str(base_dir), device="cpu", push_to_hub=False,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}, **overrides,
    )
    return PrefflowPolicy(config)


@pytest.fixture(scope="session")
def policy(base_dir):
    return make_policy(base_dir)


@pytest.fixture(scope="session")
def processors(policy):
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    return make_prefflow_pre_post_processors(policy.config)


def raw_batch(batch_size: int = 4, seed: int = 0, roles=None) -> dict:
    """A batch as lerobot-train hands it to the preprocessor (float images in [0, 1])."""
    g = torch.Generator().manual_seed(seed)
    batch = {cam: torch.rand(batch_size, 3, 64, 64, generator=g) for cam in CAMERAS}
    batch["observation.state"] = torch.rand(batch_size, STATE_DIM, generator=g) * 2 - 1
    batch["action"] = torch.rand(batch_size, ACTION_DIM, generator=g) * 2 - 1
    batch["task"] = ["insert the usb connector into the port"] * batch_size
    robot = torch.rand(batch_size, 10, ACTION_DIM, generator=g) - 0.5
    batch["observation.prefflow.robot_chunk"] = robot
    batch["observation.prefflow.human_chunk"] = robot + 0.5
    roles = roles if roles is not None else [1.0 if i % 2 == 0 else 2.0 for i in range(batch_size)]
    batch["observation.prefflow.role"] = torch.tensor(roles, dtype=torch.float32)[:, None]
    batch["index"] = torch.arange(batch_size)
    return batch


@pytest.fixture
def batch(processors):
    pre, _ = processors
    return pre(raw_batch())
