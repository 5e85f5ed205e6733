"""The real LeRobot loop in simulation (issue 22).

In-process tests check the `prefflow_sim` robot and `prefflow_scripted` teleoperator against LeRobot's own
factories and the sim's expert. The slow tests run LeRobot's console scripts in subprocesses, as a user does:
`lerobot-record` demos → `lerobot-train` base → `lerobot-rollout --strategy.type=dagger` takeovers (continuous and
corrections-only, under the keyboard driver's pseudo-terminal) → `prefflow-pairs` → `lerobot-train` scorer →
`lerobot-rollout` deployment, sync and RTC. Nothing in LeRobot is patched.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
TASK = "insert the usb connector into the port"
IMG = 32
K = 5  # converter window; the tiny base's chunk is 20
STATE_KEYS = ["x.pos", "y.pos", "z.pos", "yaw.pos", "x.vel", "y.vel", "z.vel"]
ACTION_KEYS = ["x.pos", "y.pos", "z.pos", "yaw.pos"]
CAMERAS = ["observation.images.wrist", "observation.images.front", "observation.images.side"]


def cli_env(home: Path) -> dict:
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(home), MUJOCO_GL="egl", LP_NUM_THREADS="0",
               WANDB_MODE="disabled", OMP_NUM_THREADS="1")
    # The CLIs must import this checkout (LeRobot's plugin discovery imports `lerobot_policy_prefflow`).
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    env.pop("DISPLAY", None)
    return env


def run(cmd: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=cli_env(cwd / "lerobot_home"), capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f"{cmd[0]} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc


def drive(cmd: list[str], work: Path, **kwargs) -> dict:
    """LeRobot's CLI under the keyboard driver (in this process; the CLI is its pty child)."""
    from lerobot_prefflow.sim.lerobot_robot.keyboard_driver import drive as _drive

    result = _drive(cmd, log=work / "terminal.log", env=cli_env(work / "lerobot_home"), **kwargs)
    log = (work / "terminal.log").read_text(errors="replace")
    assert result["error"] is None and result["returncode"] == 0, f"{result}\n{log[-6000:]}"
    return result


def episodes_of(root: Path, repo_id: str) -> tuple[dict, list[dict]]:
    """(info.json, per episode: {'state', 'action', 'intervention'?}) read with LeRobot's own dataset class."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    cols = ["episode_index", "frame_index", "observation.state", "action"]
    cols += ["intervention"] if "intervention" in ds.meta.features else []
    table = ds.hf_dataset.select_columns(cols)[:]
    ep = np.asarray([int(x) for x in table["episode_index"]])
    out = []
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        item = {"state": np.stack([np.asarray(table["observation.state"][r]) for r in rows]),
                "action": np.stack([np.asarray(table["action"][r]) for r in rows]),
                "frames": np.asarray([int(table["frame_index"][r]) for r in rows])}
        if "intervention" in table:
            item["intervention"] = np.asarray([bool(np.asarray(table["intervention"][r]).reshape(-1)[0])
                                               for r in rows])
        out.append(item)
    return ds.meta.info, out


def true_runs(flags: np.ndarray) -> list[int]:
    runs, n = [], 0
    for f in list(flags) + [False]:
        if f:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs


def link_messages(work: Path, name: str = "human.jsonl") -> list[dict]:
    from lerobot_prefflow.sim.lerobot_robot.link import read_all

    return read_all(work / "link" / name)


# ----------------------------------------------------------------------------------------------------------------
# In process: LeRobot's factories, the features rollout keeps, the robot's own resets, the expert
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture
def devices(tmp_path):
    """A connected robot + teleoperator built by LeRobot's factories; disconnected afterwards."""
    from lerobot.robots import make_robot_from_config
    from lerobot.teleoperators import make_teleoperator_from_config

    from lerobot_prefflow.sim.lerobot_robot.config_robot import PrefflowSimRobotConfig
    from lerobot_prefflow.sim.lerobot_robot.config_teleop import PrefflowScriptedTeleopConfig

    made = []

    def make(robot_kw: dict, teleop_kw: dict):
        sim_id = f"test-{len(made)}-{tmp_path.name}"
        robot = make_robot_from_config(PrefflowSimRobotConfig(sim_id=sim_id, image_size=IMG,
                                                              calibration_dir=tmp_path, **robot_kw))
        teleop = make_teleoperator_from_config(PrefflowScriptedTeleopConfig(sim_id=sim_id, calibration_dir=tmp_path,
                                                                            **teleop_kw))
        teleop.connect()  # before the robot, as lerobot-record does
        robot.connect()
        made.append((robot, teleop))
        return robot, teleop

    yield make
    for robot, teleop in made:
        if robot.is_connected:
            robot.disconnect()
        if teleop.is_connected:
            teleop.disconnect()


def test_lerobots_factories_build_the_plugins_and_rollout_keeps_every_feature(devices):
    from lerobot_prefflow.sim.lerobot_robot.robot import PrefflowSimRobot
    from lerobot_prefflow.sim.lerobot_robot.teleop import PrefflowScriptedTeleop

    robot, teleop = devices({}, {})
    assert isinstance(robot, PrefflowSimRobot) and isinstance(teleop, PrefflowScriptedTeleop)
    feats = robot.observation_features
    scalars = [k for k, v in feats.items() if v is float]
    cameras = {k: v for k, v in feats.items() if isinstance(v, tuple)}
    # lerobot-rollout keeps camera tuples and float features ending in .pos / .vel (rollout/context.py)
    assert scalars == STATE_KEYS and all(k.endswith((".pos", ".vel")) for k in scalars)
    assert cameras == {"wrist": (IMG, IMG, 3), "front": (IMG, IMG, 3), "side": (IMG, IMG, 3)}
    assert list(robot.action_features) == ACTION_KEYS == list(teleop.action_features)
    assert teleop.feedback_features == {}  # non-actuated: DAgger slides the follower instead
    obs = robot.get_observation()
    assert set(obs) == set(feats) and obs["wrist"].shape == (IMG, IMG, 3) and obs["wrist"].dtype == np.uint8


def test_demo_ticks_are_the_sims_expert_demo_and_the_robot_resets_itself(devices):
    """Ticked as lerobot-record ticks (no keyboard link: the human starts at once), the robot + teleop reproduce
    `prefflow-sim demos`' expert rollout of the same seed exactly; the robot then holds the finished episode for
    `hold_steps` steps and resets itself to the next seed."""
    from lerobot_prefflow.sim.env import PrefFlowInsertionEnv
    from lerobot_prefflow.sim.expert import run_expert_episode

    env = PrefFlowInsertionEnv("usb", "demo", IMG, observation_type="agent_pos")
    expected = []
    ref = run_expert_episode(env, seed=0, on_step=lambda o, a, i: expected.append((o["agent_pos"], a)))
    env.close()
    assert ref["success"]

    robot, teleop = devices({"hold_steps": 3}, {"mode": "demo"})
    got, episodes = [], []
    for _ in range(ref["steps"] + 3 + 1):
        obs = robot.get_observation()
        episodes.append(robot.session.episode.index)
        action = teleop.get_action()
        got.append((np.array([obs[k] for k in STATE_KEYS]), np.array([action[k] for k in ACTION_KEYS])))
        robot.send_action(action)
    n = ref["steps"]
    np.testing.assert_allclose(np.stack([g[0] for g in got[:n]]), np.stack([e[0] for e in expected]), atol=1e-6)
    np.testing.assert_array_equal(np.stack([g[1] for g in got[:n]]), np.stack([e[1] for e in expected]))
    assert episodes == [0] * (n + 3) + [1]  # held for 3 steps after success, then episode 1
    assert robot.session.episode.seed == 1 and robot.session.episode.steps == 1


def test_the_robot_never_resets_during_a_correction(devices):
    robot, teleop = devices({"episode_length": 5, "hold_steps": 0, "split": "deploy", "seeds": "takeovers"},
                            {"mode": "takeover"})
    human = teleop.human
    for _ in range(10):  # DAgger CORRECTING: the teleop is asked every tick, past the episode's time limit
        robot.get_observation()
        robot.send_action(teleop.get_action())
    assert robot.session.episode.index == 0 and robot.session.episode.finished
    robot.get_observation()
    robot.send_action({k: v for k, v in zip(ACTION_KEYS, robot.session.target, strict=True)})  # PAUSED: not asked
    assert [c["frames"] for c in human.corrections] == [10] and human.corrections[0]["reason"] == "external"
    robot.get_observation()  # released: the next tick starts the next episode
    assert robot.session.episode.index == 1 and robot.session.episode.seed == 100_001
    tally = robot.session.tally
    assert (tally.episodes, tally.successes, tally.takeovers, tally.takeover_frames) == (1, 0, 1, 10)


def test_the_robot_ends_with_one_summary_line(devices, caplog):
    robot, teleop = devices({"episode_length": 5, "hold_steps": 1, "seeds": "evaluation"}, {"mode": "demo"})
    for _ in range(13):  # two episodes of 5 steps + 1 held, then one step of the third
        robot.get_observation()
        robot.send_action(teleop.get_action())
    with caplog.at_level(logging.INFO, logger="lerobot_prefflow.sim.lerobot_robot.robot"):
        robot.disconnect()
    lines = [r.getMessage() for r in caplog.records if "takeover frames" in r.getMessage()]
    assert len(lines) == 1 and lines[0].endswith(": 2 episodes, 0 successes, 0 takeovers, 0 takeover frames")


def test_the_robot_writes_one_result_line_per_finished_episode(devices, tmp_path):
    results = tmp_path / "results.jsonl"
    robot, teleop = devices({"episode_length": 5, "hold_steps": 1, "split": "deploy", "seeds": "evaluation",
                             "results_file": str(results)}, {"mode": "demo"})
    for _ in range(13):  # 5 steps + 1 held, twice, then one step of episode 2
        robot.get_observation()
        robot.send_action(teleop.get_action())
    lines = [json.loads(line) for line in results.read_text().splitlines()]
    assert [(r["episode"], r["seed"], r["steps"], r["success"], r["time_limit"]) for r in lines] == \
        [(0, 300_000, 5, False, True), (1, 300_001, 5, False, True)]
    assert {r["task"] for r in lines} == {"usb"} and robot.session.episode.index == 2


def test_a_results_file_of_another_run_is_refused_unless_appending(devices, tmp_path):
    results = tmp_path / "results.jsonl"
    results.write_text('{"episode": 0}\n')
    with pytest.raises(FileExistsError, match="results_append=true"):
        devices({"results_file": str(results)}, {"mode": "demo"})
    robot, _ = devices({"results_file": str(results), "results_append": True}, {"mode": "demo"})
    assert robot.is_connected and results.read_text() == '{"episode": 0}\n'


@pytest.mark.parametrize("seeded", [True, False])
def test_each_episode_seeds_the_policys_noise_with_its_own_seed(devices, seeded):
    """Paired deployments: at an episode's first observation torch's generator is seeded with the episode's seed,
    so two policies on the same seeds draw the same flow noise (torch.initial_seed() reads the last manual seed)."""
    torch.manual_seed(12345)
    robot, teleop = devices({"episode_length": 3, "hold_steps": 1, "seeds": "evaluation",
                             "seed_policy_noise": seeded}, {"mode": "demo"})
    first_draws = {}
    for _ in range(9):  # 3 steps + 1 held, twice, then episode 2
        robot.get_observation()
        draw = torch.randn(3)  # the policy's first draw after this observation
        first_draws.setdefault((robot.session.episode.index, robot.session.episode.seed), draw)
        robot.send_action(teleop.get_action())
    assert [key for key in first_draws] == [(0, 300_000), (1, 300_001), (2, 300_002)]
    for (_, seed), draw in first_draws.items():
        paired = torch.equal(draw, torch.randn(3, generator=torch.Generator().manual_seed(seed)))
        assert paired == seeded, seed
    if not seeded:
        assert torch.initial_seed() == 12345


def test_a_teleop_without_its_robot_says_how_to_pair_them(tmp_path):
    from lerobot.teleoperators import make_teleoperator_from_config

    from lerobot_prefflow.sim.lerobot_robot.config_teleop import PrefflowScriptedTeleopConfig

    teleop = make_teleoperator_from_config(PrefflowScriptedTeleopConfig(sim_id="nobody", calibration_dir=tmp_path))
    teleop.connect()
    try:
        with pytest.raises(ConnectionError, match=r"--robot.sim_id=X --teleop.sim_id=X"):
            teleop.get_action()
    finally:
        teleop.disconnect()


def test_configs_refuse_bad_values_with_the_fix():
    from lerobot_prefflow.sim.lerobot_robot.config_robot import PrefflowSimRobotConfig
    from lerobot_prefflow.sim.lerobot_robot.config_teleop import PrefflowScriptedTeleopConfig

    with pytest.raises(ValueError, match="one of ethernet, usb, sata, charger"):
        PrefflowSimRobotConfig(task="hdmi")
    with pytest.raises(ValueError, match="camera_names"):
        PrefflowSimRobotConfig(camera_names=["top"])
    with pytest.raises(ValueError, match="takeover"):
        PrefflowScriptedTeleopConfig(mode="dagger")


def test_the_driver_refuses_commands_it_cannot_drive():
    from lerobot_prefflow.sim.lerobot_robot.keyboard_driver import check_command

    base = ["lerobot-rollout", "--teleop.type=prefflow_scripted", "--teleop.mode=takeover", "--teleop.link_dir=x"]
    assert check_command([*base, "--strategy.type=dagger"]) == ("dagger", Path("x"))
    with pytest.raises(SystemExit, match="--strategy.type=dagger"):
        check_command([*base, "--strategy.type=sentry"])
    with pytest.raises(SystemExit, match="--teleop.link_dir"):
        check_command(["lerobot-record", "--teleop.type=prefflow_scripted"])
    with pytest.raises(SystemExit, match="--teleop.mode=demo"):
        check_command(["lerobot-record", "--teleop.type=prefflow_scripted", "--teleop.mode=takeover",
                       "--teleop.link_dir=x"])


def test_the_driver_says_how_to_resume_or_remove_an_earlier_runs_dataset(tmp_path):
    """A failed rollout leaves its dataset folder; LeRobot's rerun would die on a bare FileExistsError."""
    from lerobot_prefflow.sim.lerobot_robot.keyboard_driver import check_command

    root = tmp_path / "rollout_usb"
    (root / "meta").mkdir(parents=True)
    cmd = ["lerobot-rollout", "--strategy.type=dagger", "--teleop.type=prefflow_scripted", "--teleop.mode=takeover",
           "--teleop.link_dir=x", f"--dataset.root={root}", "--strategy.smooth_handover=false"]
    with pytest.raises(SystemExit, match=r"already exists .*--resume=true.*rm -r"):
        check_command(cmd)
    assert check_command([*cmd, "--resume=true"])[0] == "dagger"


# ----------------------------------------------------------------------------------------------------------------
# LeRobot's console scripts
# ----------------------------------------------------------------------------------------------------------------
ROBOT_FLAGS = ["--robot.type=prefflow_sim", f"--robot.image_size={IMG}", "--robot.task=usb"]
COMMON = [f"--dataset.single_task={TASK}", "--dataset.push_to_hub=false", "--dataset.no_stamp=true",
          "--play_sounds=false"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> dict:
    work = tmp_path_factory.mktemp("record")
    cmd = [str(BIN / "lerobot-record"), *ROBOT_FLAGS, "--teleop.type=prefflow_scripted", "--teleop.mode=demo",
           f"--teleop.link_dir={work / 'link'}", "--dataset.repo_id=local/demos_usb",
           f"--dataset.root={work / 'demos'}", "--dataset.num_episodes=2", "--dataset.episode_time_s=30",
           "--dataset.reset_time_s=30", *COMMON]
    summary = drive(cmd, work, timeout=400)
    return {"work": work, "root": work / "demos", "summary": summary}


@pytest.mark.slow
def test_lerobot_record_writes_the_sims_expert_demos(demos):
    from lerobot_prefflow.sim.env import PrefFlowInsertionEnv
    from lerobot_prefflow.sim.expert import run_expert_episode

    info, eps = episodes_of(demos["root"], "local/demos_usb")
    feats = info["features"]
    assert info["robot_type"] == "prefflow_sim" and info["fps"] == 30 and info["total_episodes"] == 2
    assert feats["observation.state"]["names"] == STATE_KEYS and feats["action"]["names"] == ACTION_KEYS
    assert all(feats[c]["dtype"] == "video" and tuple(feats[c]["shape"]) == (IMG, IMG, 3) for c in CAMERAS)
    assert "intervention" not in feats
    # one key per demo end and one per reset phase (n), nothing re-recorded
    assert [k["key"] for k in demos["summary"]["keys"]] == ["n", "n", "n"]
    assert [r.get("kept") for r in demos["summary"]["recordings"]] == [True, True]
    for seed, ep in enumerate(eps):
        env = PrefFlowInsertionEnv("usb", "demo", IMG, observation_type="agent_pos")
        expected = []
        ref = run_expert_episode(env, seed=seed, on_step=lambda o, a, i, e=expected: e.append((o["agent_pos"], a)))
        env.close()
        n = ref["steps"]
        # The human's hands wait for recording to begin: a few still frames at the start (the start pose), then
        # exactly the sim's expert demo of that seed; the recording ends within a few frames of the success.
        first = expected[0][1]
        idle = next((o for o in range(6) if np.array_equal(ep["action"][o], first)), None)
        assert idle is not None, ep["action"][:6]
        np.testing.assert_allclose(ep["action"][:idle], np.repeat(ep["action"][:1], idle, axis=0))  # still
        np.testing.assert_allclose(ep["state"][0], expected[0][0], atol=1e-6)
        np.testing.assert_array_equal(ep["action"][idle:idle + n], np.stack([a for _, a in expected]))
        np.testing.assert_allclose(ep["state"][idle:idle + n], np.stack([s for s, _ in expected]), atol=1e-6)
        assert idle + n <= len(ep["action"]) <= idle + n + 5
        np.testing.assert_array_equal(ep["frames"], np.arange(len(ep["frames"])))
    starts = [m for m in link_messages(demos["work"]) if m.get("event") == "demo_start"]
    assert [m["episode"] for m in starts] == [0, 1]
    # LeRobot's plugin discovery found both types (the CLI built them) and nothing imported MuJoCo before connect()
    log = (demos["work"] / "terminal.log").read_text(errors="replace")
    assert "PrefflowScriptedTeleop connected: mode demo" in log and "PrefflowSimRobot connected" in log
    assert "prefflow_sim: MuJoCo not imported before connect()" in log
    assert "Svt[info]" not in log and "moov atom" not in log  # no encoder banners per video (quiet.py)


@pytest.fixture(scope="module")
def base(demos, tmp_path_factory) -> Path:
    """pi05_small trained by `lerobot-train` on the recorded demos (2 steps: the loop, not the skill, is tested),
    after the demos' quantiles were made exact (LeRobot averages per-episode quantiles; see data/stats.py)."""
    from lerobot_prefflow.data.stats import write_global_quantiles

    write_global_quantiles(demos["root"])
    out = tmp_path_factory.mktemp("base") / "train"
    run([str(BIN / "lerobot-train"), "--policy.type=pi05_small", "--dataset.repo_id=local/demos_usb",
         f"--dataset.root={demos['root']}", f"--output_dir={out}", "--steps=2", "--save_freq=2",
         "--batch_size=4", "--policy.device=cpu", "--policy.push_to_hub=false", "--trackio.enable=false",
         "--num_workers=0", "--log_freq=1", "--policy.chunk_size=20", "--policy.n_action_steps=10",
         f"--policy.image_resolution=[{IMG},{IMG}]", "--policy.num_inference_steps=3"], cwd=out.parent)
    return out / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.slow
def test_lerobot_train_trains_pi05_small_on_the_recorded_demos(base):
    config = json.loads((base / "config.json").read_text())
    assert config["type"] == "pi05_small" and config["chunk_size"] == 20
    assert config["input_features"]["observation.state"]["shape"] == [7]
    assert sorted(k for k, v in config["input_features"].items() if v["type"] == "VISUAL") == sorted(CAMERAS)
    assert (base / "model.safetensors").is_file() and (base / "policy_preprocessor.json").is_file()


def rollout_cmd(work: Path, base: Path, repo_id: str, *extra: str) -> list[str]:
    return [str(BIN / "lerobot-rollout"), "--strategy.type=dagger", f"--policy.path={base}", *ROBOT_FLAGS,
            "--robot.split=deploy", "--robot.seeds=takeovers", "--robot.episode_length=90", "--robot.hold_steps=5",
            "--teleop.type=prefflow_scripted", "--teleop.mode=takeover", f"--teleop.link_dir={work / 'link'}",
            f"--dataset.repo_id={repo_id}", f"--dataset.root={work / 'takeovers'}", *COMMON,
            "--return_to_initial_position=false", "--device=cpu", *extra]


@pytest.fixture(scope="module")
def continuous(base, tmp_path_factory) -> dict:
    """record_autonomous=true, LeRobot's default smooth handover, and a human who pauses once per correction to
    look again (the join DAgger cannot mark)."""
    work = tmp_path_factory.mktemp("dagger_continuous")
    cmd = rollout_cmd(work, base, "local/rollout_usb", "--strategy.record_autonomous=true",
                      "--teleop.look_again_after=4", "--teleop.look_again_steps=4", "--robot.episode_length=150")
    summary = drive(cmd, work, timeout=400, episodes=2)
    return {"work": work, "root": work / "takeovers", "summary": summary}


@pytest.mark.slow
def test_dagger_continuous_tags_the_scripted_humans_corrections(continuous, demos):
    info, eps = episodes_of(continuous["root"], "local/rollout_usb")
    demo_info, _ = episodes_of(demos["root"], "local/demos_usb")
    feats = info["features"]
    assert (feats["intervention"]["dtype"], tuple(feats["intervention"]["shape"])) == ("bool", (1,))
    assert feats["intervention"]["names"] is None
    assert {k: v for k, v in feats.items() if k != "intervention"} == demo_info["features"]  # same robot, same columns
    assert info["total_episodes"] == 1  # continuous: one episode per ~200 MB of video
    flags = eps[0]["intervention"]
    messages = link_messages(continuous["work"])
    corrections = [m for m in messages if m.get("event") == "correction"]
    ended = [m for m in messages if m.get("event") == "episode_end"]
    assert len(ended) >= 2 and len(corrections) >= 1, messages
    # Each correction is one unbroken run of True frames, its look-again pause included (a join: PAUSED ticks are
    # not recorded). DAgger asks the non-actuated teleop once more, unrecorded, for the slide target at each
    # PAUSED -> CORRECTING: at the takeover and after the pause.
    resumed = [sum(len(p) == 2 for p in c["pauses"]) for c in corrections]  # a pause the time limit ended has 1
    assert true_runs(flags) == [c["frames"] - 1 - r for c, r in zip(corrections, resumed, strict=True)]
    assert sum(resumed) >= 1  # at least one join was recorded
    assert (~flags).sum() > 0  # the policy's frames are recorded too
    keys = [k["key"] for k in continuous["summary"]["keys"]]
    assert keys.count("esc") == 1 and keys[-1] == "esc"
    # per correction: space, tab (take over), tab, tab (look again), then tab, space (hand back)
    transitions = [(t["from"], t["to"]) for t in continuous["summary"]["transitions"]]
    assert transitions.count(("paused", "correcting")) == len(corrections) + sum(resumed)


@pytest.fixture(scope="module")
def corrections_only(base, tmp_path_factory) -> dict:
    work = tmp_path_factory.mktemp("dagger_corrections")
    cmd = rollout_cmd(work, base, "local/rollout_usb_corrections", "--strategy.record_autonomous=false",
                      "--strategy.smooth_handover=false", "--dataset.num_episodes=2")
    summary = drive(cmd, work, timeout=400, episodes=6)
    return {"work": work, "root": work / "takeovers", "summary": summary}


@pytest.mark.slow
def test_dagger_corrections_only_writes_one_episode_per_correction(corrections_only):
    info, eps = episodes_of(corrections_only["root"], "local/rollout_usb_corrections")
    corrections = [m for m in link_messages(corrections_only["work"]) if m.get("event") == "correction"]
    assert 1 <= len(corrections) <= 2 and info["total_episodes"] == len(corrections)
    assert corrections_only["summary"]["corrections_saved"] == len(corrections)
    # no smooth handover: every answered action is a recorded frame, all flagged
    assert [len(e["intervention"]) for e in eps] == [c["frames"] for c in corrections]
    assert all(e["intervention"].all() for e in eps)
    assert all(c["unasked_steps"] == 0 for c in corrections)


D = 1  # --scored_offset of the continuous pairs: the scorer guides steps [1, 1 + K), RTC's usual delay here


def expected_parts(flags_per_episode: list[np.ndarray], corrections: list[dict]) -> list[int]:
    """Segment lengths once each joined run is cut where its correction paused (the human's log is the truth;
    LeRobot's smooth handover asks once, unrecorded, at every PAUSED -> CORRECTING)."""
    runs = [n for flags in flags_per_episode for n in true_runs(flags)]
    assert len(runs) == len(corrections)
    parts = []
    for n, c in zip(runs, corrections, strict=True):
        resumed = sum(len(p) == 2 for p in c["pauses"])
        u = (c["frames"] - n) // (1 + resumed)
        cuts = [a - u * (j + 1) for j, a in enumerate(c["answers_at_pauses"][:resumed])]
        parts += list(np.diff([0, *cuts, n]))
    return parts


@pytest.fixture(scope="module")
def pairs(continuous, demos, base, tmp_path_factory) -> dict:
    """`prefflow-pairs` on the continuous DAgger recording, its joins cut by the scripted human's log."""
    out = tmp_path_factory.mktemp("pairs") / "pairs_usb"
    log = continuous["work"] / "link" / "human.jsonl"
    proc = run([str(BIN / "prefflow-pairs"), "--takeovers.repo_id=local/rollout_usb",
                f"--takeovers.root={continuous['root']}", f"--takeovers.segments_file={log}",
                f"--demos.root={demos['root']}", "--demos.repo_id=local/demos_usb", f"--policy.path={base}",
                "--policy.device=cpu", f"--scored_steps={K}", f"--scored_offset={D}", "--progress=false",
                "--output.repo_id=local/pairs_usb", f"--output.root={out}"], cwd=out.parent)
    return {"root": out, "stdout": proc.stdout}


@pytest.mark.slow
def test_prefflow_pairs_cuts_dagger_joins_at_the_humans_pauses(pairs, continuous, demos):
    _, eps = episodes_of(continuous["root"], "local/rollout_usb")
    _, demo_eps = episodes_of(demos["root"], "local/demos_usb")
    corrections = [m for m in link_messages(continuous["work"]) if m.get("event") == "correction"]
    parts = expected_parts([e["intervention"] for e in eps], corrections)
    resumed = sum(sum(len(p) == 2 for p in c["pauses"]) for c in corrections)
    meta = json.loads((pairs["root"] / "meta" / "prefflow_pairs.json").read_text())
    stats = meta["stats"]
    assert stats["joins_from_segments_file"] == resumed >= 1 and stats["joins_split"] == resumed
    assert stats["segments"] == len(parts) == len(true_runs(eps[0]["intervention"])) + resumed
    assert stats["windows"] == sum(max(0, n - (D + K) + 1) for n in parts) > 0
    assert stats["anchors"] == sum(max(0, len(e["action"]) - (D + K) + 1) for e in demo_eps)
    assert stats["mixed_episodes"] == 1 and meta["plan"]["scored_offset"] == D
    info = json.loads((pairs["root"] / "meta" / "info.json").read_text())
    assert info["total_frames"] == stats["windows"] + stats["anchors"]
    assert "joins split (segments file / state jumps)" in pairs["stdout"]


@pytest.mark.slow
def test_prefflow_pairs_reads_a_corrections_only_recording(corrections_only, base, tmp_path):
    from lerobot_prefflow.scripts.prefflow_pairs import main as prefflow_pairs

    _, eps = episodes_of(corrections_only["root"], "local/rollout_usb_corrections")
    link = corrections_only["work"] / "link" / "human.jsonl"
    assert prefflow_pairs(["--takeovers.repo_id=local/rollout_usb_corrections",
                           f"--takeovers.root={corrections_only['root']}", f"--takeovers.segments_file={link}",
                           f"--policy.path={base}", "--policy.device=cpu", f"--scored_steps={K}", "--progress=false",
                           "--output.repo_id=local/pairs_c", f"--output.root={tmp_path / 'pairs'}"]) == 0
    stats = json.loads((tmp_path / "pairs" / "meta" / "prefflow_pairs.json").read_text())["stats"]
    assert stats["windows"] == sum(max(0, len(e["intervention"]) - K + 1) for e in eps) > 0
    assert stats["corrections_only_episodes"] == len(eps) and stats["joins_split"] == 0


@pytest.fixture(scope="module")
def scorer(pairs, base, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scorer") / "train"
    run([str(BIN / "lerobot-train"), "--policy.type=prefflow", f"--policy.base_path={base}",
         "--dataset.repo_id=local/pairs_usb", f"--dataset.root={pairs['root']}", f"--policy.scored_steps={K}",
         f"--policy.scored_offset={D}", "--policy.device=cpu", "--policy.push_to_hub=false", "--trackio.enable=false",
         "--num_workers=0", "--steps=2", "--save_freq=2", "--batch_size=4", "--log_freq=1", f"--output_dir={out}"],
        cwd=out.parent)
    return out / "checkpoints" / "last" / "pretrained_model"


def deploy(scorer: Path, work: Path, *extra: str) -> tuple[list[dict], str]:
    """lerobot-rollout's base strategy (the policy drives, nothing is recorded) until the robot finished 2
    episodes; returns the robot's results file and LeRobot's log."""
    results = work / "results.jsonl"
    proc = run([str(BIN / "lerobot-rollout"), "--strategy.type=base", f"--policy.path={scorer}", *ROBOT_FLAGS,
                "--robot.split=deploy", "--robot.seeds=evaluation", "--robot.episode_length=30", "--robot.hold_steps=2",
                f"--robot.results_file={results}", "--robot.stop_after_episodes=2", f"--task={TASK}", "--device=cpu",
                "--play_sounds=false", "--return_to_initial_position=false", *extra], cwd=work, timeout=300)
    return [json.loads(line) for line in results.read_text().splitlines()], proc.stdout + proc.stderr


@pytest.mark.slow
def test_the_whole_loop_through_lerobots_commands(demos, base, continuous, pairs, scorer, tmp_path):
    """lerobot-record demos -> lerobot-train base -> lerobot-rollout DAgger -> prefflow-pairs -> lerobot-train
    prefflow -> lerobot-rollout deployment, synchronous and with RTC (the fixtures ran the earlier commands and
    asserted their exit codes)."""
    from lerobot_prefflow.sim.seeds import SEED_BASES

    assert json.loads((demos["root"] / "meta" / "info.json").read_text())["total_episodes"] == 2
    assert (base / "model.safetensors").is_file() and (continuous["root"] / "meta" / "info.json").is_file()
    config = json.loads((scorer / "config.json").read_text())
    assert (config["type"], config["scored_steps"], config["scored_offset"]) == ("prefflow", K, D)
    assert config["base_path"] == str(base) and config["rtc_config"] is None
    for name, extra in {"sync": [], "rtc": ["--inference.type=rtc", "--inference.rtc.execution_horizon=10"]}.items():
        work = tmp_path / name
        work.mkdir()
        results, log = deploy(scorer, work, *extra)
        assert [r["seed"] for r in results] == [SEED_BASES["evaluation"], SEED_BASES["evaluation"] + 1], name
        assert all(isinstance(r["success"], bool) and 1 <= r["steps"] <= 30 for r in results), results
        assert all(r["time_limit"] == (not r["success"]) for r in results)
        assert "Policy loaded: type=prefflow" in log and "stop_after_episodes" in log, log[-3000:]
        assert ("RTC inference thread started" in log) == (name == "rtc"), log[-3000:]
