"""LeRobot 0.7's policy server serves a prefflow scorer: `lerobot.remote_inference.load_deployment` (what
`lerobot-policy-server` runs before it listens) loads a trained-style checkpoint, and its `PolicyRunner` returns
guided chunks. In process, no transport (Zenoh is an optional extra)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from .conftest import ACTION_DIM, CAMERAS, STATE_DIM, make_policy

remote = pytest.importorskip("lerobot.remote_inference")


@pytest.fixture(scope="module")
def checkpoint(base_dir, tmp_path_factory):
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    policy = make_policy(base_dir)  # guidance.weight = 1.0, the default
    pre, post = make_prefflow_pre_post_processors(policy.config)
    # as lerobot-train leaves a trained checkpoint: every dataset column is an input, the pairs-only ones too
    policy.config.input_features = {
        **{c: PolicyFeature(FeatureType.VISUAL, (3, 64, 64)) for c in CAMERAS},
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        "observation.prefflow.human_chunk": PolicyFeature(FeatureType.STATE, (10, ACTION_DIM)),
        "observation.prefflow.role": PolicyFeature(FeatureType.STATE, (1,)),
    }
    ckpt = tmp_path_factory.mktemp("served") / "ckpt"
    for part in (policy, pre, post):
        part.save_pretrained(ckpt)
    return ckpt


def test_policy_server_loads_and_serves_guided_chunks(checkpoint):
    from lerobot.inference import FeatureSpec, ObservationSnapshot
    from lerobot.remote_inference import ServerConfig, load_deployment
    from lerobot.remote_inference.configs import ExecutionConfig, ModelConfig
    from lerobot.transport import ZenohConfig

    features = [FeatureSpec(c, (64, 64, 3), "uint8", kind="rgb", semantics="camera") for c in CAMERAS]
    features.append(FeatureSpec("observation.state", (STATE_DIM,), "float32", semantics="state"))
    cfg = ServerConfig(deployment="prefflow", model=ModelConfig(repo_or_path=str(checkpoint), device="cpu", tf32=None),
                       execution=ExecutionConfig(warmup_calls=1, supported_modes=["chunk"]), semantics="test",
                       features=features, action_feature=FeatureSpec("action", (ACTION_DIM,), "float32",
                                                                      semantics="action"),
                       # required by the config; load_deployment opens no transport (nothing listens here)
                       zenoh=ZenohConfig(listen_endpoints=["tcp/127.0.0.1:7447"]))
    runner, _ = load_deployment(cfg)
    assert type(runner.policy).__name__ == "PrefflowPolicy"
    assert not any(k.startswith("observation.prefflow.") for k in runner.policy.config.input_features)
    assert runner.capabilities.prediction_steps == runner.policy.backbone.chunk_size
    assert runner.capabilities.execution_steps == runner.policy.config.n_action_steps

    rng = np.random.default_rng(0)
    obs = ObservationSnapshot({f.name: rng.integers(0, 255, f.shape).astype(np.uint8) if f.kind == "rgb"
                               else rng.uniform(-1, 1, f.shape).astype(np.float32) for f in features},
                              0.0, "insert the usb connector into the port", observation_id="o1")
    torch.manual_seed(0)
    served = runner.predict(obs)
    chunk = np.asarray(served.canonical_actions)
    assert chunk.shape[-1] == ACTION_DIM and np.isfinite(chunk).all()
    # guided under the server's inference mode: ∇F was taken at every flow step, finite
    stats = runner.policy.last_guidance_stats
    steps = runner.policy.config.num_inference_steps or runner.policy.backbone.num_inference_steps
    assert len(stats.grad_norms) == steps and stats.non_finite_steps == 0
    assert all(torch.isfinite(g).all() and (g > 0).all() for g in stats.grad_norms)
