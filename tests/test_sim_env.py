"""The insertion env, its geometry, the scripted expert and the LeRobot EnvConfig (CPU, offline, fast)."""

from __future__ import annotations

import hashlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import lerobot_prefflow.sim as sim
from lerobot_prefflow.sim import seeds
from lerobot_prefflow.sim.env import MAX_STEP_POS, MAX_STEP_YAW, MAX_STEP_Z, PrefFlowInsertionEnv
from lerobot_prefflow.sim.expert import ScriptedExpert, run_expert_episode
from lerobot_prefflow.sim.scene import BOARD_HALF, board_boxes, port_rects
from lerobot_prefflow.sim.tasks import TASK_SPECS, TASKS

INFO_KEYS = {"is_success", "insertion_depth", "lateral_err", "yaw_err"}


@pytest.fixture(scope="module")
def state_envs():
    envs = {t: gym.make(sim.gym_id(t), observation_type="agent_pos") for t in TASKS}
    yield envs
    for e in envs.values():
        e.close()


def test_observation_action_info_contract():
    env = gym.make(sim.gym_id("usb"))
    try:
        obs, info = env.reset(seed=0)
        assert set(obs) == {"pixels", "agent_pos"}
        assert set(obs["pixels"]) == {"wrist", "front", "side"}
        for img in obs["pixels"].values():
            assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert obs["agent_pos"].shape == (7,) and obs["agent_pos"].dtype == np.float32
        assert INFO_KEYS <= set(info) and info["is_success"] is False
        assert env.action_space.shape == (4,)
        assert env._max_episode_steps == sim.DEFAULT_EPISODE_LENGTH
        base = env.unwrapped
        assert base.task == base.task_description == "insert the usb connector into the port"
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
        obs2, reward, term, trunc, info2 = env.step(base.target)
        assert INFO_KEYS <= set(info2) and reward == 0.0 and not term and not trunc
        # the wrist image differs between cameras (three distinct views)
        assert not np.array_equal(obs["pixels"]["wrist"], obs["pixels"]["front"])
    finally:
        env.close()
    assert env.unwrapped._renderer is None


def test_image_size_is_configurable():
    env = PrefFlowInsertionEnv(task="sata", image_size=32)
    try:
        obs, _ = env.reset(seed=1)
        assert obs["pixels"]["side"].shape == (32, 32, 3)
    finally:
        env.close()


def test_action_is_rate_limited_and_clipped():
    env = PrefFlowInsertionEnv(task="usb", observation_type="agent_pos")
    env.reset(seed=0)
    far = env.to_action([1.0, -1.0, 1.0, 3.0])  # a world target far outside the workspace
    before = env.world_target
    env.step(far)
    delta = env.world_target - before
    assert np.allclose(np.abs(delta[:2]), MAX_STEP_POS) and np.isclose(abs(delta[2]), MAX_STEP_Z)
    assert np.isclose(abs(delta[3]), MAX_STEP_YAW)
    for _ in range(80):
        env.step(far)
    assert env.world_target[0] == pytest.approx(0.07) and env.world_target[1] == pytest.approx(-0.07)


def test_actions_and_state_are_in_the_detector_frame():
    env = PrefFlowInsertionEnv(task="usb", split="deploy", observation_type="agent_pos")
    obs, _ = env.reset(seed=3)
    est = env.port_estimate
    # The state's pose is the tip relative to the detected port; the frame's origin at depth is the seated pose.
    assert np.allclose(obs["agent_pos"][:4], env.to_action(np.r_[env.tip_pos, env.tip_yaw]), atol=1e-6)
    assert np.allclose(env.to_action(np.r_[est[:2], 0.01, est[2]]), [0, 0, 0.01, 0], atol=1e-12)
    for _ in range(40):  # command the frame's origin at hover height: the tip goes to the *estimated* port
        obs, *_ = env.step(np.array([0.0, 0.0, 0.01, 0.0]))
    assert np.allclose(env.tip_pos[:2], est[:2], atol=2e-5) and abs(env.tip_yaw - est[2]) < 1e-3
    assert np.abs(obs["agent_pos"][:2]).max() < 2e-5
    # ...which at deploy is off the true port by the detector's bias.
    assert env.port_errors()["lateral_err"] > 0.2e-3


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_fixed_seeds(task, state_envs):
    env = state_envs[task]
    results = []
    for split in ("demo", "deploy"):
        env_split = gym.make(sim.gym_id(task), observation_type="agent_pos", split=split)
        results += [run_expert_episode(env_split, s) for s in seeds.episode_seeds("validation", 10)]
        env_split.close()
    assert all(r["success"] for r in results), [r["seed"] for r in results if not r["success"]]
    assert max(r["steps"] for r in results) < 150  # well inside the 300-step limit
    assert env is not None


@pytest.mark.parametrize("task", TASKS)
def test_expert_recovers_from_jammed_and_misaligned_states(task, state_envs):
    env = state_envs[task]
    base = env.unwrapped
    spec = TASK_SPECS[task]
    rng = np.random.default_rng(0)
    for k in range(6):
        env.reset(seed=1000 + k)
        px, py, pyaw = base.port_pose
        if k % 2 == 0:  # pressed onto the board, 2-4 clearances off
            ang = rng.uniform(0, 2 * np.pi)
            d = rng.uniform(2, 4) * spec.clearance
            start = [px + d * np.cos(ang), py + d * np.sin(ang), 0.0, pyaw]
        else:  # right above the port, yawed beyond the limit
            start = [px, py, 0.0005, pyaw + rng.choice([-1, 1]) * 3 * spec.yaw_limit]
        env.reset(seed=1000 + k, options={"start": start})
        for _ in range(10):  # a policy keeps pushing: the peg is jammed
            _, _, term, _, info = env.step(base.to_action(np.array(start) - [0, 0, 0.004, 0]))
        assert not term and not info["is_success"]
        assert info["insertion_depth"] < 0.001
        expert = ScriptedExpert(spec, seed=k)
        expert.takeover(base.privileged_state())
        for _ in range(250):
            _, _, term, _, info = env.step(expert.act(base.privileged_state()))
            if term:
                break
        assert info["is_success"], (task, k, info)


@pytest.mark.parametrize("task", TASKS)
def test_blocked_or_misaligned_peg_is_never_success(task, state_envs):
    env = state_envs[task]
    base = env.unwrapped
    spec = TASK_SPECS[task]
    for offset, yaw in [(1.3 * spec.clearance, 0.0), (0.0, 1.5 * spec.yaw_limit), (0.004, 0.0)]:
        env.reset(seed=7)
        px, py, pyaw = base.port_pose
        start = np.array([px + offset, py, 0.003, pyaw + yaw])
        env.reset(seed=7, options={"start": start})
        for i in range(60):  # push straight down, as hard as the actuators allow
            _, _, term, _, info = env.step(base.to_action([start[0], start[1], -0.02, start[3]]))
            assert not term and not info["is_success"]
        assert info["insertion_depth"] < 0.0005  # sitting on the board top
        assert base.wrist_force()[2] > 10.0  # and pressing on it
    # Teleport the tip to full depth but outside the port (inside the board material): still not a success.
    env.reset(seed=7)
    px, py, pyaw = base.port_pose
    base.data.qpos[:4] = [px + spec.x_max + 0.01, py, -spec.depth, pyaw]
    import mujoco

    mujoco.mj_forward(base.model, base.data)
    err = base.port_errors()
    assert err["insertion_depth"] >= spec.depth - 1e-6 and not base._is_success()
    # ...while the aligned, seated pose is one.
    base.data.qpos[:4] = [px, py, -spec.depth, pyaw]
    mujoco.mj_forward(base.model, base.data)
    assert base._is_success()


def _rollout_hash(task: str, seed: int, n: int = 40) -> str:
    env = PrefFlowInsertionEnv(task=task)
    h = hashlib.sha256()
    try:
        obs, _ = env.reset(seed=seed)
        expert = ScriptedExpert(env.spec_task, seed=seed)
        expert.reset(env.privileged_state())
        for _ in range(n):
            for cam in ("wrist", "front", "side"):
                h.update(obs["pixels"][cam].tobytes())
            h.update(env.data.qpos.tobytes())
            obs, *_ = env.step(expert.act(env.privileged_state()))
    finally:
        env.close()
    return h.hexdigest()


def test_seeded_runs_are_bit_identical():
    a, b = _rollout_hash("charger", 3), _rollout_hash("charger", 3)
    assert a == b
    assert _rollout_hash("charger", 4) != a


def test_reset_uses_only_the_seed():
    env = PrefFlowInsertionEnv(task="usb", observation_type="agent_pos")
    env.reset(seed=11)
    p1 = env.port_pose.copy()
    env.reset(seed=12)
    env.reset(seed=11)
    assert np.array_equal(env.port_pose, p1)



def test_port_detector_is_unbiased_at_demo_and_biased_at_deploy():
    """The detector (the state's frame): same port poses on both splits, a calibrated detector only at ``demo``."""
    demo = PrefFlowInsertionEnv(task="usb", observation_type="agent_pos")
    deploy = PrefFlowInsertionEnv(task="usb", split="deploy", observation_type="agent_pos")
    errors = {}
    for name, env in (("demo", demo), ("deploy", deploy)):
        rows = []
        for s in range(300):
            obs, _ = env.reset(seed=s)
            tip_in_frame = env.to_action(np.r_[env.tip_pos, env.tip_yaw])  # the state is relative to the estimate
            assert np.allclose(obs["agent_pos"][:4], tip_in_frame, atol=1e-6)
            assert np.abs(env.port_pose[:2]).max() <= 0.015
            rows.append(env.port_estimate - env.port_pose)
        errors[name] = np.array(rows)
    for name, env in (("demo", demo), ("deploy", deploy)):
        noise_xy, noise_yaw = env.split_spec.port_estimate_noise
        standard_error = np.array([noise_xy, noise_xy, noise_yaw]) / np.sqrt(len(errors[name]))
        assert np.all(np.abs(errors[name].mean(0) - env.split_spec.bias_for("usb")) < 4 * standard_error)
    assert np.abs(deploy.split_spec.bias_for("usb")[:2]).max() > 2 * deploy.split_spec.port_estimate_noise[0]
    assert demo.split_spec.port_estimate_bias == (0.0, 0.0, 0.0)
    assert errors["demo"][:, 0].std() == pytest.approx(demo.split_spec.port_estimate_noise[0], rel=0.2)
    assert errors["deploy"][:, 2].std() == pytest.approx(deploy.split_spec.port_estimate_noise[1], rel=0.2)
    for s in (0, 7):  # the estimate does not change the port and start poses a seed gives
        demo.reset(seed=s)
        deploy.reset(seed=s)
        assert np.array_equal(demo.port_pose, deploy.port_pose)


@pytest.mark.parametrize("task", TASKS)
def test_board_boxes_tile_the_board_minus_the_port(task):
    holes = port_rects(TASK_SPECS[task])
    boxes = board_boxes(holes)
    area = sum(4 * hx * hy for _, _, hx, hy in boxes)
    # hole rects may overlap (e.g. ethernet's tab touches the body); sample the union on a grid
    xs = np.linspace(-0.012, 0.012, 481)
    xx, yy = np.meshgrid(xs, xs)
    inside = np.zeros_like(xx, dtype=bool)
    for r in holes:
        inside |= (np.abs(xx - r.cx) < r.hx) & (np.abs(yy - r.cy) < r.hy)
    hole_area = inside.mean() * 0.024**2
    assert area + hole_area == pytest.approx((2 * BOARD_HALF) ** 2, rel=1e-3)
    for cx, cy, hx, hy in boxes:  # no box intrudes into the port
        for r in holes:
            assert abs(cx - r.cx) >= hx + r.hx - 1e-12 or abs(cy - r.cy) >= hy + r.hy - 1e-12


def test_seed_ranges_are_disjoint():
    ranges = [set(seeds.episode_seeds(p, 1000)) for p in seeds.SEED_BASES]
    for i in range(len(ranges)):
        for j in range(i + 1, len(ranges)):
            assert not ranges[i] & ranges[j]
    assert seeds.seed_purpose(seeds.EVAL_SEED_BASE + 5) == "evaluation"
    with pytest.raises(ValueError, match="outside"):
        seeds.episode_seeds("demos", 10, offset=seeds.SEED_RANGE_SIZE)


def test_env_config_features_and_vector_env():
    """LeRobot 0.7 builds the env from the config's `sim_settings()` (`lerobot.envs.make_env`) as a `LocalVectorEnv`
    returning canonical observations; the descriptor names the state and action components."""
    from lerobot.envs import make_env
    from lerobot.envs.utils import env_to_policy_features

    from lerobot_prefflow.sim.configuration import PrefFlowInsertionEnvConfig
    from lerobot_prefflow.sim.tasks import ACTION_NAMES, STATE_NAMES

    cfg = PrefFlowInsertionEnvConfig(task="ethernet", episode_length=20, split="deploy")
    assert cfg.type == "prefflow_insertion" and cfg.gym_id == "lerobot_prefflow/ethernet"
    pf = env_to_policy_features(cfg)
    assert pf["observation.state"].shape == (7,) and pf["action"].shape == (4,)
    assert {k: v.shape for k, v in pf.items() if k.startswith("observation.images")} == {
        f"observation.images.{c}": (3, 64, 64) for c in ("wrist", "front", "side")
    }
    vec = make_env(cfg, n_envs=2, use_async_envs=False)["ethernet"][0]
    try:
        obs, info = vec.reset(seed=[0, 1])
        assert vec.call("_max_episode_steps") == (20, 20)
        assert list(vec.call("task_description")) == ["insert the ethernet cable into the port"] * 2
        assert obs["observation.images.front"].shape == (2, 64, 64, 3)
        assert obs["observation.state"].shape == (2, 7)
        state = next(f for f in vec.descriptor.features if f.name == "observation.state")
        assert state.names == STATE_NAMES and vec.descriptor.action_feature.names == ACTION_NAMES
        assert vec.descriptor.control_mode == "position"
        assert vec.descriptor.config["kwargs"]["gym_kwargs"]["split"] == "deploy"
        _, _, _, _, info = vec.step(obs["observation.state"][:, :4])  # hold the tip where it is
        assert info["is_success"].shape == (2,) and not info["is_success"].any()
    finally:
        vec.close()
    with pytest.raises(ValueError, match="ethernet"):
        PrefFlowInsertionEnvConfig(task="hdmi")


def test_configuration_module_imports_without_mujoco():
    code = (
        "import sys; import lerobot_prefflow.sim.configuration as c; "
        "assert 'mujoco' not in sys.modules, 'mujoco imported'; "
        "from lerobot.envs.configs import EnvConfig; "
        "assert EnvConfig.get_choice_class('prefflow_insertion') is c.PrefFlowInsertionEnvConfig; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_vector_env_reports_success_like_lerobot_eval_reads_it():
    """The expert's actions, found on a plain gym env, replayed on LeRobot's vector env with the same seed: the
    episode terminates with success in `info["is_success"]`, where lerobot-eval 0.7 reads it (no autoreset)."""
    from lerobot.envs import make_env

    from lerobot_prefflow.sim.configuration import PrefFlowInsertionEnvConfig

    seed = seeds.EVAL_SEED_BASE
    env = gym.make(sim.gym_id("usb"), observation_type="agent_pos")
    env.reset(seed=seed)
    base = env.unwrapped
    expert = ScriptedExpert(base.spec_task, seed=0)
    expert.reset(base.privileged_state())
    actions = []
    for _ in range(200):
        actions.append(expert.act(base.privileged_state()))
        _, _, term, trunc, _ = env.step(actions[-1])
        if term or trunc:
            break
    assert term and not trunc
    env.close()

    vec = make_env(PrefFlowInsertionEnvConfig(task="usb", obs_type="agent_pos"), n_envs=1)["usb"][0]
    try:
        vec.reset(seed=[seed])
        for action in actions:
            _, reward, term, trunc, info = vec.step(np.asarray(action, np.float32)[None])
        assert term[0] and not trunc[0] and reward[0] == 1.0
        assert bool(info["is_success"][0]) is True
    finally:
        vec.close()


def test_true_port_in_frame_is_the_action_that_targets_the_true_port():
    env = PrefFlowInsertionEnv(task="usb", split="deploy", observation_type="agent_pos")
    env.reset(seed=3)
    seated = np.r_[env.port_pose[:2], 0.0, env.port_pose[2]]
    assert np.allclose(env.true_port_in_frame(), env.to_action(seated), atol=1e-9)
    assert np.abs(env.true_port_in_frame()[:2]).max() > 1e-4  # the deploy detector's bias shows up
