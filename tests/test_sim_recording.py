"""Demo and takeover recording (LeRobotDataset v3, DAgger schema), the CLI, and lerobot-eval on the env.

CPU and offline. The "real" policy is a tiny randomly initialised ACT built here (no downloads), saved with its
processors exactly like a training run would.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_prefflow.rollout.dataset import INTERVENTION_KEY, dataset_features
from lerobot_prefflow.rollout.episodes import run_takeover_episode
from lerobot_prefflow.rollout.gate import GateConfig, TakeoverGate
from lerobot_prefflow.rollout.recording import record_takeovers
from lerobot_prefflow.rollout.scripted_policy import BiasedScriptedPolicy
from lerobot_prefflow.rollout.video import save_video
from lerobot_prefflow.scripts import prefflow_sim as cli
from lerobot_prefflow.sim import make_env, seeds
from lerobot_prefflow.sim.tasks import TASK_SPECS

os.environ.setdefault("HF_HUB_OFFLINE", "1")
BIN = Path(sys.executable).parent
CAMS = ("wrist", "front", "side")
# The DAgger strategy's extra feature, verbatim from lerobot/rollout/context.py (LeRobot 0.6).
DAGGER_INTERVENTION_FEATURE = {"dtype": "bool", "shape": (1,), "names": None}


def _load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/test", root=root)


@pytest.fixture(scope="module")
def tiny_act(tmp_path_factory) -> Path:
    """A tiny ACT (random weights, no pretrained backbone) matching the env's features, plus its processors."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inp = {"observation.state": PolicyFeature(FeatureType.STATE, (7,))}
    for c in CAMS:
        inp[f"observation.images.{c}"] = PolicyFeature(FeatureType.VISUAL, (3, 64, 64))
    cfg = ACTConfig(
        input_features=inp, output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        pretrained_backbone_weights=None, dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1,
        n_decoder_layers=1, chunk_size=5, n_action_steps=5, use_vae=False, device="cpu",
    )
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    stats = {
        "observation.state": {"mean": torch.zeros(7), "std": torch.full((7,), 0.05)},
        # Centred 5 cm off the board centre, so the random policy drifts away from the port and needs takeovers.
        "action": {"mean": torch.tensor([0.05, 0.05, 0.03, 0.0]), "std": torch.tensor([0.02, 0.02, 0.03, 0.1])},
    }
    for c in CAMS:
        stats[f"observation.images.{c}"] = {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out = tmp_path_factory.mktemp("tiny_act")
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def test_demos_cli_writes_a_valid_dataset_and_refuses_to_overwrite(tmp_path, capsys):
    root = tmp_path / "demos_sata"
    assert cli.main(["demos", "--task", "sata", "--episodes", "2", f"--output.root={root}", "--no-progress",
                     "--output.repo_id=local/demos_sata"]) == 0
    assert "wrote 2 expert demos" in capsys.readouterr().out
    ds = _load(root)
    assert ds.meta.total_episodes == 2
    assert set(ds.meta.video_keys) == {f"observation.images.{c}" for c in CAMS}
    assert tuple(ds.meta.features["observation.state"]["shape"]) == (7,)
    from lerobot_prefflow.data.stats import global_quantiles

    exact = global_quantiles(root, ["observation.state", "action"])  # not LeRobot's averaged per-episode ones
    for key in exact:
        np.testing.assert_allclose(np.asarray(ds.meta.stats[key]["q01"]), exact[key]["q01"], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(ds.meta.stats[key]["q99"]), exact[key]["q99"], rtol=1e-6)
    assert INTERVENTION_KEY not in ds.meta.features
    item = ds[0]
    assert item["observation.images.front"].shape == (3, 64, 64)
    assert item["task"] == TASK_SPECS["sata"].description
    actions = np.stack(ds.hf_dataset["action"])
    assert actions.shape[1] == 4 and np.abs(actions[:, :2]).max() <= 0.07
    # the last frame of every demo is right before the successful insertion: deep in the port
    states = np.stack(ds.hf_dataset["observation.state"])
    ep = np.array(ds.hf_dataset["episode_index"])
    for e in (0, 1):
        assert states[ep == e][-1, 2] < -TASK_SPECS["sata"].depth + 0.004
    # a second run must not replace it silently, and no partial folder is left behind
    with pytest.raises(SystemExit, match="--overwrite"):
        cli.main(["demos", "--task", "sata", "--episodes", "1", f"--output.root={root}", "--no-progress"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos_sata"]
    assert cli.main(["demos", "--task", "sata", "--episodes", "1", f"--output.root={root}", "--no-progress",
                     "--overwrite"]) == 0
    assert _load(root).meta.total_episodes == 1


def test_gate_rules():
    spec = TASK_SPECS["usb"]
    gate = TakeoverGate(spec, GateConfig())

    def state(depth=-0.002, mis=0.0, lateral=0.0, vz=-0.01, fz=0.0, tip=(0.0, 0.0), success=False):
        return {"insertion_depth": depth, "misalignment": mis, "lateral_err": lateral, "is_success": success,
                "tip_vel": np.array([0, 0, vz]), "wrist_force": np.array([0, 0, fz]),
                "tip_pos": np.array([tip[0], tip[1], -depth])}

    assert gate.check(state(mis=2 * spec.clearance, lateral=0.001), 10) == "misaligned"
    assert gate.check(state(mis=0.5 * spec.clearance, lateral=0.0002), 10) is None
    assert gate.check(state(depth=-0.02, mis=2 * spec.clearance, lateral=0.001), 10) is None  # still high
    assert gate.check(state(mis=2 * spec.clearance, lateral=0.001, vz=0.02), 10) is None  # lifting away
    for _ in range(20):
        gate.observe(state(depth=0.003, fz=10.0))
    assert gate.check(state(depth=0.003, mis=0.0, fz=10.0, vz=0.0), 30) == "jammed"  # stuck half way
    gate.reset()
    assert gate.check(state(depth=-0.03, lateral=0.04), 20) is None  # far, but early in the episode
    assert gate.check(state(depth=-0.03, lateral=0.04), 120) == "drift"
    assert gate.check(state(depth=-0.03, tip=(0.069, 0.0)), 5) == "drift"  # at the workspace edge
    assert gate.check(state(depth=spec.depth, success=True, fz=30.0), 50) is None


def test_takeover_recorder_writes_the_dagger_schema(tmp_path):
    env = make_env("usb", "deploy")
    policy = BiasedScriptedPolicy(env, bias=2.0, seed=0)
    try:
        summary = record_takeovers(policy, "usb", 2, tmp_path / "to", env=env, progress=False,
                                   videos_dir=tmp_path / "videos")
    finally:
        env.close()
    ds = _load(tmp_path / "to")
    demo_features = dataset_features(64)
    user_features = {k: v for k, v in ds.meta.features.items()
                     if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    assert set(user_features) == set(demo_features) | {INTERVENTION_KEY}
    iv = ds.meta.features[INTERVENTION_KEY]
    assert (iv["dtype"], tuple(iv["shape"]), iv["names"]) == ("bool", (1,), None)
    assert {**DAGGER_INTERVENTION_FEATURE} == dataset_features(64, intervention=True)[INTERVENTION_KEY]
    flags = np.array(ds.hf_dataset[INTERVENTION_KEY]).reshape(-1)
    assert flags.dtype == bool and flags.any() and not flags.all()
    assert ds.meta.total_frames == sum(e["steps"] for e in summary["per_episode"])
    assert int(flags.sum()) == sum(e["takeover_steps"] for e in summary["per_episode"])
    # the biased stand-in jams without help; with the scripted takeovers every episode succeeds
    assert summary["success_rate"] == 1.0 and summary["takeovers_per_episode"] >= 1
    assert all(r in ("misaligned", "jammed", "drift") for e in summary["per_episode"] for r in e["reasons"])
    # frames inside each recorded segment are flagged, the others are not
    ep = np.array(ds.hf_dataset["episode_index"])
    for i, e in enumerate(summary["per_episode"]):
        f = flags[ep == i]
        expect = np.zeros_like(f)
        for s, t in e["segments"]:
            expect[s:t] = True
        assert np.array_equal(f, expect)
    stats = json.loads((tmp_path / "to" / "meta" / "prefflow_takeovers.json").read_text())
    assert stats["episodes"] == 2 and len(stats["per_episode"]) == 2
    assert len(list((tmp_path / "videos").glob("*.mp4"))) == 2


def test_takeovers_fix_what_the_stand_in_policy_gets_wrong():
    env = make_env("charger", "deploy", observation_type="agent_pos")
    policy = BiasedScriptedPolicy(env, bias=2.0, seed=1)
    seed_list = seeds.episode_seeds("takeovers", 4)
    no_help = [run_takeover_episode(env, policy, s, GateConfig(max_takeovers=0)) for s in seed_list]
    helped = [run_takeover_episode(env, policy, s) for s in seed_list]
    env.close()
    assert not any(s.success for s in no_help) and all(s.takeovers == 0 for s in no_help)
    assert all(s.success for s in helped)
    for s in helped:
        assert 1 <= s.takeovers <= GateConfig().max_takeovers
        assert 0.5 < s.takeover_seconds < 5.0
        assert s.segments[0][0] >= GateConfig().reaction_delay


def test_save_video_roundtrip(tmp_path):
    import av

    frames = [np.full((64, 190, 3), i * 10, dtype=np.uint8) for i in range(12)]
    p = save_video(frames, tmp_path / "v.mp4")
    with av.open(str(p)) as c:
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(decoded) == 12 and decoded[0].shape == (64, 190, 3)
    assert abs(int(decoded[5].mean()) - 50) <= 3


def test_video_cli(tmp_path, capsys):
    out = tmp_path / "usb.mp4"
    assert cli.main(["video", "--task", "usb", "--seed", "0", "--out", str(out), "--image-size", "48"]) == 0
    assert out.stat().st_size > 1000 and "success=True" in capsys.readouterr().out


def test_cli_errors_say_what_to_do(tmp_path):
    with pytest.raises(SystemExit, match="policy.path"):
        cli.main(["takeovers", "--task", "usb", "--episodes", "1", f"--output.root={tmp_path / 'x'}"])
    with pytest.raises(SystemExit, match="config.json"):
        cli.main(["takeovers", "--task", "usb", "--episodes", "1", f"--output.root={tmp_path / 'x'}",
                  f"--policy.path={tmp_path}"])
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_takeovers_cli_with_a_real_lerobot_policy(tiny_act, tmp_path):
    root = tmp_path / "to_act"
    out = subprocess.run(
        [str(BIN / "prefflow-sim"), "takeovers", f"--policy.path={tiny_act}", "--task", "usb", "--episodes", "2",
         "--episode-length", "120", f"--output.root={root}", "--no-progress"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "success rate" in out.stdout and "takeovers/episode" in out.stdout
    ds = _load(root)
    assert ds.meta.total_episodes == 2
    assert ds.meta.features[INTERVENTION_KEY]["dtype"] == "bool"
    stats = json.loads((root / "meta" / "prefflow_takeovers.json").read_text())
    assert ds.meta.total_frames == sum(e["steps"] for e in stats["per_episode"]) == 240  # random ACT never inserts
    flags = np.array(ds.hf_dataset[INTERVENTION_KEY]).reshape(-1)
    assert int(flags.sum()) == sum(e["takeover_steps"] for e in stats["per_episode"])
    assert all(e["takeovers"] >= 1 for e in stats["per_episode"])  # the drifting random policy gets corrected
    assert [e["seed"] for e in stats["per_episode"]] == seeds.episode_seeds("takeovers", 2)


@pytest.mark.slow
def test_lerobot_eval_runs_on_the_env(tiny_act, tmp_path):
    out_dir = tmp_path / "eval"
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={tiny_act}", "--env.type=prefflow_insertion",
           "--env.task=usb", "--env.episode_length=30", "--eval.n_episodes=2", "--eval.batch_size=2",
           "--eval.use_async_envs=true", "--policy.device=cpu", f"--output_dir={out_dir}",
           "--env.discover_packages_path=lerobot_prefflow.sim", "--seed=300000"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    info = json.loads((out_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and overall["pc_success"] == 0.0  # random weights never insert
    assert info["per_task"][0]["metrics"]["successes"] == [False, False]
    assert len(list((out_dir / "videos").rglob("*.mp4"))) == 2


def test_prefflow_sim_demos_prints_no_video_encoder_banners(tmp_path):
    """SVT-AV1's `Svt[info]` banner and FFmpeg's muxer line would print once per camera and episode (quiet.py)."""
    proc = subprocess.run([sys.executable, "-m", "lerobot_prefflow.scripts.prefflow_sim", "demos", "--task", "usb", "--episodes",
                           "1", f"--output.root={tmp_path / 'd'}", "--no-progress", "--output.repo_id=local/d"],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout + proc.stderr
    assert "wrote 1 expert demos" in out
    assert "Svt[" not in out and "moov atom" not in out, out[-2000:]
