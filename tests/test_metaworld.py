"""Meta-World through LeRobot's own env (`--env.type=prefflow_metaworld`): config, image size, the scripted expert,
the disagreement takeover and the errors (CPU, offline).

The first tests run in every venv (Meta-World missing included); the rest need the `[metaworld]` extra
(`PREFFLOW_EXTRAS=sim,bench,test,metaworld bash scripts/setup_env.sh`) and are skipped without it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from lerobot_prefflow import metaworld as mw
from lerobot_prefflow.metaworld.configuration import PrefFlowMetaworldEnvConfig

ROOT = Path(__file__).resolve().parents[1]


HAVE_METAWORLD = mw.is_installed()
needs_metaworld = pytest.mark.skipif(
    not HAVE_METAWORLD, reason="Meta-World (the [metaworld] extra, with its pinned MuJoCo) is not installed in this "
                               "venv: PREFFLOW_EXTRAS=sim,bench,test,metaworld bash scripts/setup_env.sh")


def run_python(code: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


# ---------------------------------------------------------------- every venv

def test_without_metaworld_the_config_names_the_extra():
    """Meta-World blocked (as good as not installed): importing the env config imports neither Meta-World nor MuJoCo,
    the env type registers, and building the config, or the env module, fails at once with the install command."""
    code = """
import sys
sys.modules["metaworld"] = None
from lerobot.envs.configs import EnvConfig
from lerobot_prefflow.metaworld.configuration import PrefFlowMetaworldEnvConfig
print("LOADED:", sorted(m for m in ("metaworld", "mujoco") if sys.modules.get(m) is not None))
assert EnvConfig.get_choice_class("prefflow_metaworld") is PrefFlowMetaworldEnvConfig
for build in (lambda: PrefFlowMetaworldEnvConfig(task="assembly-v3"),
              lambda: __import__("lerobot_prefflow.metaworld.env")):
    try:
        build()
    except ImportError as err:
        print("ERROR:", err)
"""
    out = run_python(code)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "LOADED: []" in out.stdout.splitlines()
    errors = [line for line in out.stdout.splitlines() if line.startswith("ERROR:")]
    assert len(errors) == 2
    for line in errors:
        assert "pip install -e '.[metaworld]'" in line and "metaworld is not installed" in line
        assert mw.MUJOCO_PIN in line


def test_an_unknown_task_lists_the_valid_ones():
    assert len(mw.tasks()) == 50 and "assembly-v3" in mw.tasks()
    with pytest.raises(ValueError) as err:
        PrefFlowMetaworldEnvConfig(task="asembly-v3")
    message = str(err.value)
    assert "'asembly-v3' is not a Meta-World v3 task" in message
    assert all(task in message for task in mw.tasks())
    with pytest.raises(ValueError, match="'easy' is a difficulty group"):
        PrefFlowMetaworldEnvConfig(task="easy")
    with pytest.raises(ValueError, match="one task at a time"):
        PrefFlowMetaworldEnvConfig(task="reach-v3,push-v3")
    assert mw.canonical_task("metaworld-assembly-v3") == "assembly-v3"  # LeRobot's prefix, accepted


@pytest.mark.parametrize("kwargs, match", [
    ({"image_size": 8}, "use 16 to 480"), ({"image_size": 481}, "use 16 to 480"),
    ({"episode_length": 501}, "use 1 to 500"), ({"shadow_size": -1}, "use >= 0"), ({"obs_type": "state"}, "obs_type"),
])
def test_bad_settings_are_refused_before_meta_world_is_needed(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PrefFlowMetaworldEnvConfig(task="reach-v3", **kwargs)


def test_mujoco_versions_metaworld_cannot_build_on_are_named_with_the_pin():
    for mujoco in ("3.17.0", "4.1.0", "4.2.0"):
        problem = mw.version_problem("3.0.0", mujoco)
        assert problem is not None and f"mujoco {mujoco}" in problem and f"pip install '{mw.MUJOCO_PIN}'" in problem
    for mujoco in ("3.8.0", "3.16.0"):
        assert mw.version_problem("3.0.0", mujoco) is None
    assert mw.version_problem("3.1.1", "4.2.0") is None  # another Meta-World: not measured, not refused


def test_the_extra_installs_what_the_errors_name():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert f"metaworld=={mw.METAWORLD_VERSION}" in extras["metaworld"]
    assert mw.MUJOCO_PIN.replace(" ", "") in extras["metaworld"]
    assert "lerobot_policy_prefflow[bench]" in extras["metaworld"]  # one install runs the preset and its report


def test_setup_env_refuses_unknown_extras(tmp_path):
    out = subprocess.run(["bash", str(ROOT / "scripts" / "setup_env.sh")], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "PREFFLOW_EXTRAS": "sim,metawrold",
                                           "PREFFLOW_VENV_ROOT": str(tmp_path)})
    assert out.returncode != 0
    assert "PREFFLOW_EXTRAS names metawrold" in out.stderr and "metaworld" in out.stderr
    assert list(tmp_path.iterdir()) == []  # refused before anything was built


def test_disagreement_takeover_decisions():
    """FlowDAgger's gate, fed made-up actions: the L2 gap over the 4-D action against the threshold (>= takes over),
    then the hold (to the episode's end, or `hold_steps`), with the segments and trigger gaps it records."""
    from lerobot_prefflow.metaworld.takeover import DisagreementTakeover

    expert = np.array([0.5, 0.0, 0.0, 1.0])
    held = DisagreementTakeover(threshold=0.5)
    assert held.decide(expert + [0.3, 0, 0, 0], expert) is False  # 0.3 < 0.5: the base drives
    assert held.decide(expert + [0.3, 0.4, 0, 0], expert) is True  # 0.5 >= 0.5: the expert takes over
    assert held.expert_holds() and held.decide(None, expert) is True  # and holds, without asking the base
    assert held.segments == [(1, 3)] and held.trigger_gaps == pytest.approx([0.5])

    back = DisagreementTakeover(threshold=0.5, hold_steps=2)
    decisions = [back.decide(p, expert) for p in (expert - [0, 0, 0, 1], None, expert, expert, expert + [0, 0, 0, -2])]
    assert decisions == [True, True, False, False, True]  # a 2-step hold, back to the base, a second takeover
    assert back.segments == [(0, 2), (4, 5)] and back.trigger_gaps == pytest.approx([1.0, 2.0])
    back.reset()
    assert back.segments == [] and not back.intervening
    with pytest.raises(ValueError, match="base's action is needed"):
        back.decide(None, expert)
    with pytest.raises(ValueError, match="positive"):
        DisagreementTakeover(threshold=0)
    with pytest.raises(ValueError, match="hold_steps"):
        DisagreementTakeover(hold_steps=0)


# ---------------------------------------------------------------- with the [metaworld] extra

@needs_metaworld
def test_the_env_renders_at_the_configured_size_through_lerobot_make_env():
    from lerobot.envs import make_env
    from lerobot.envs.utils import env_to_policy_features

    cfg = PrefFlowMetaworldEnvConfig(task="reach-v3", image_size=48, episode_length=3)
    assert {k: v.shape for k, v in env_to_policy_features(cfg).items()} == {
        "action": (4,), "observation.image": (3, 48, 48), "observation.state": (4,)}
    vec = make_env(cfg, n_envs=2)["reach-v3"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        assert obs["observation.image"].shape == (2, 48, 48, 3) and obs["observation.image"].dtype == np.uint8
        assert obs["observation.state"].shape == (2, 4)
        assert vec.descriptor.action_feature.shape == (4,) and vec.descriptor.control_mode == "delta"
        assert vec.descriptor.robot_type == "sawyer" and vec.descriptor.fps == 80
        assert list(vec.call("task_description")) == [mw.task_description("reach-v3")] * 2
        for _ in range(3):
            obs, _, terminated, truncated, info = vec.step(np.zeros((2, 4), np.float32))
        assert obs["observation.image"].shape == (2, 48, 48, 3)
        assert truncated.all() and not terminated.any() and info["is_success"].shape == (2,)
    finally:
        vec.close()


@needs_metaworld
def test_the_env_keeps_the_raw_39d_state_and_renders_each_size():
    from lerobot_prefflow.metaworld.env import make_env

    for size in (32, 96):
        env = make_env("assembly-v3", image_size=size, episode_length=5)
        try:
            obs, _ = env.reset(seed=3)
            base = env.unwrapped
            assert obs["pixels"].shape == (size, size, 3) == env.observation_space["pixels"].shape
            assert base.raw_state.shape == (39,) and np.allclose(base.raw_state[:4], obs["agent_pos"])
            obs, *_ = env.step(np.array([0.5, 0, 0, 0], np.float32))
            assert obs["pixels"].shape == (size, size, 3) and np.allclose(base.raw_state[:4], obs["agent_pos"])
        finally:
            env.close()


@needs_metaworld
def test_the_scripted_expert_solves_assembly():
    from lerobot_prefflow.metaworld.env import make_env
    from lerobot_prefflow.metaworld.expert import run_episode

    env = make_env("assembly-v3")
    try:
        frames = []
        result = run_episode(env, seed=0, on_frame=lambda obs, action, human: frames.append((action, human)))
    finally:
        env.close()
    assert result.success and result.steps < 200 and result.segments == [(0, result.steps)]
    assert len(frames) == result.steps and all(human for _, human in frames)
    assert all(a.shape == (4,) and np.abs(a).max() <= 1.0 for a, _ in frames)


@needs_metaworld
def test_the_expert_wants_the_raw_state_and_a_known_task():
    from lerobot_prefflow.metaworld.env import PrefFlowMetaworldEnv
    from lerobot_prefflow.metaworld.expert import MetaworldExpert

    with pytest.raises(ValueError, match="raw 39-D state"):
        MetaworldExpert("assembly-v3").act(np.zeros(4))
    with pytest.raises(ValueError, match="not a Meta-World v3 task"):
        MetaworldExpert("assembly")
    with pytest.raises(ValueError, match="not a Meta-World v3 task"):
        PrefFlowMetaworldEnv(task="assembly")


@needs_metaworld
def test_the_expert_takes_over_a_base_that_goes_astray_and_finishes():
    """A base that does what the expert does for 20 steps and then pulls away: the takeover starts on step 20,
    holds to the end, and the expert completes the task."""
    from lerobot_prefflow.metaworld.env import make_env
    from lerobot_prefflow.metaworld.expert import MetaworldExpert, run_episode

    env = make_env("assembly-v3")

    class Astray:
        def reset(self):
            self.t, self.expert = 0, MetaworldExpert("assembly-v3")

        def act(self, obs, task):
            self.t += 1
            action = self.expert.act(env.unwrapped.raw_state)
            return action if self.t <= 20 else np.array([0.0, -1.0, 1.0, -1.0], np.float32)

    try:
        result = run_episode(env, seed=1, policy=Astray())
    finally:
        env.close()
    assert result.segments[0][0] == 20 and len(result.segments) == 1 and result.segments[0][1] == result.steps
    assert result.success and result.expert_steps == result.steps - 20 and result.trigger_gaps[0] >= 0.5


def test_the_base_is_trained_at_the_image_size_the_env_renders(tmp_path):
    """`--set image_size=96` must reach the base: its config's 64 × 64 would otherwise resize the images back."""
    from types import SimpleNamespace

    from lerobot_prefflow.experiments.metaworld_pipeline import MetaworldBenchmark
    from lerobot_prefflow.experiments.pipeline import Benchmark

    fake = SimpleNamespace(preset=SimpleNamespace(image_size=96, base_overrides=()))
    assert MetaworldBenchmark.base_train_args(fake) == ["--policy.image_resolution=[96,96]"]
    assert Benchmark.base_train_args(fake) == []  # the insertion sim's base keys and commands stay as they were
    # `--set base_overrides=[...]` reaches the base's lerobot-train, in both simulators
    fake.preset.base_overrides = ("policy.vision_patch_size=8",)
    assert MetaworldBenchmark.base_train_args(fake) == ["--policy.image_resolution=[96,96]",
                                                        "--policy.vision_patch_size=8"]
    assert Benchmark.base_train_args(fake) == ["--policy.vision_patch_size=8"]


def test_a_base_override_that_is_not_a_policy_flag_is_refused_naming_the_form():
    from dataclasses import replace

    from lerobot_prefflow.experiments.presets import PRESETS

    assert replace(PRESETS["metaworld"], base_overrides=("policy.vision_width=64",)).base_overrides
    with pytest.raises(ValueError, match=r"policy\.<field>=<value>"):
        replace(PRESETS["metaworld"], base_overrides=("--policy.vision_width=64",))
    with pytest.raises(ValueError, match="base_overrides"):
        replace(PRESETS["metaworld"], base_overrides=("steps=5",))
