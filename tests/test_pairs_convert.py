"""`prefflow-pairs` end to end on CPU: DAgger / HIL-SERL datasets written with LeRobot's own `LeRobotDataset.create`,
a small random pi05 base, 1 and 2 processes, kill + resume, bad inputs, and lerobot-train on the output."""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from lerobot_prefflow.data.convert import run
from lerobot_prefflow.data.work import KILL_AFTER_ENV
from lerobot_prefflow.scripts import prefflow_pairs
from lerobot_prefflow.data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, SEED, SOURCE_EPISODE, SOURCE_FRAME
from lerobot_prefflow.data.testing import write_demo_dataset, write_takeover_dataset
from lerobot_prefflow.data.windows import pair_seed

T, F = True, False
K = 10
CAMS = ["observation.images.wrist", "observation.images.front"]
BIN = Path(sys.executable).parent
# ep0 mixed: back-to-back segments one frame apart, the second touching the episode end;
# ep1 corrections-only; ep2 only a segment shorter than K; ep3 autonomous only.
FLAGS = [[F] * 3 + [T] * 12 + [F] + [T] * 11, [T] * 13, [F] * 4 + [T] * 6 + [F] * 3, [F] * 6]
EXPECTED_WINDOWS = [(0, 3), (0, 4), (0, 5), (0, 16), (0, 17), (1, 0), (1, 1), (1, 2), (1, 3)]
DEMO_LENGTHS = [12, 6]
EXPECTED_ANCHORS = [(0, 0), (0, 1), (0, 2)]


def env():
    e = dict(os.environ, HF_HUB_OFFLINE="1", PYTHONUNBUFFERED="1")
    e.pop(KILL_AFTER_ENV, None)
    return e


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    d = tmp_path_factory.mktemp("pairs_convert")
    write_takeover_dataset(d / "dagger", FLAGS, repo_id="local/rollout_dagger")
    write_demo_dataset(d / "demos", DEMO_LENGTHS)
    write_pi05_small_checkpoint(d / "base", CAMS, 10, 4, image_size=32)
    return d


def args(d: Path, out: Path, *extra) -> list[str]:
    return [
        "--takeovers.repo_id=local/rollout_dagger", f"--takeovers.root={d / 'dagger'}",
        "--demos.repo_id=local/demos_test", f"--demos.root={d / 'demos'}",
        f"--policy.path={d / 'base'}", "--policy.batch_size=3", "--policy.device=cpu",
        "--output.repo_id=local/pairs_test", f"--output.root={out}", "--progress=false", *extra,
    ]


def table(root: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(f) for f in sorted(glob.glob(str(root / "data" / "*" / "*.parquet")))],
                     ignore_index=True)


def col(df: pd.DataFrame, key: str) -> np.ndarray:
    return np.stack([np.stack(v) if isinstance(v, np.ndarray) and v.dtype == object else np.asarray(v)
                     for v in df[key]])


def assert_same_pairs(a: Path, b: Path) -> None:
    ta, tb = table(a), table(b)
    assert list(ta.columns) == list(tb.columns)
    for key in ta.columns:
        assert np.array_equal(col(ta, key), col(tb, key)), key  # bit for bit
    ia, ib = (json.loads((r / "meta" / "info.json").read_text()) for r in (a, b))
    assert ia["total_episodes"] == ib["total_episodes"] and ia["total_frames"] == ib["total_frames"]


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def first(data):
    """One in-process conversion; the reference output for every identity check."""
    before = (tree_digest(data / "dagger"), tree_digest(data / "demos"))
    result = run(prefflow_pairs.parse_args(args(data, data / "out1")))
    assert (tree_digest(data / "dagger"), tree_digest(data / "demos")) == before  # inputs never modified
    return data / "out1", result


def test_exact_windows_chunks_and_schema(data, first):
    out, result = first
    df = table(out)
    role = col(df, ROLE).reshape(-1)
    ep, fr = col(df, SOURCE_EPISODE).reshape(-1), col(df, SOURCE_FRAME).reshape(-1)
    pairs = role == 1.0
    assert list(zip(ep[pairs].tolist(), fr[pairs].tolist(), strict=True)) == EXPECTED_WINDOWS
    assert list(zip(ep[~pairs].tolist(), fr[~pairs].tolist(), strict=True)) == EXPECTED_ANCHORS
    assert set(role.tolist()) == {1.0, 2.0}

    human, robot, action = col(df, HUMAN_CHUNK), col(df, ROBOT_CHUNK), col(df, "action")
    assert human.shape == robot.shape == (len(df), K, 4)
    # Source actions encode (episode, frame, dim): a^H must be exactly the K recorded actions of the window.
    frames = fr[:, None] + np.arange(K)[None]
    expected = (ep[:, None, None] + frames[..., None] / 1000 + np.arange(4)[None, None] / 10).astype(np.float32)
    assert np.array_equal(human, expected)
    assert np.array_equal(action, human[:, 0])
    assert np.all(robot[~pairs] == 0) and np.all(np.isfinite(robot[pairs]))
    assert len({r.tobytes() for r in robot[pairs]}) == pairs.sum()  # one distinct sample per pair

    seeds = col(df, SEED).reshape(-1)
    assert seeds[pairs].tolist() == [pair_seed(0, e, f) for e, f in EXPECTED_WINDOWS]
    assert np.all(seeds[~pairs] == -1)

    # One output episode per source episode with pairs / per demo episode; episodes never mix sources.
    out_ep = col(df, "episode_index").reshape(-1)
    assert out_ep.tolist() == [0] * 5 + [1] * 4 + [2] * 3
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3 and info["total_frames"] == 12 and info["codebase_version"].startswith("v3")
    assert set(info["features"]) >= {*CAMS, "observation.state", "action", HUMAN_CHUNK, ROBOT_CHUNK, ROLE, SEED}
    assert "intervention" not in info["features"]
    assert all(info["features"][c]["dtype"] == "video" for c in CAMS)  # like the source
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert {"observation.state", "action", ROBOT_CHUNK} <= set(stats)

    card = (out / "README.md").read_text()
    fingerprint = json.loads((out / "meta" / "prefflow_pairs.json").read_text())["base"]["fingerprint"]
    assert fingerprint.startswith("sha256:") and fingerprint in card
    assert "local/rollout_dagger" in card and "| pairs (role = 1) | 9," in card and "$" not in card
    assert not (out.parent / ".out1.prefflow-work").exists()

    s = result["stats"]
    assert (s["takeover_episodes"], s["corrections_only_episodes"], s["mixed_episodes"],
            s["episodes_without_takeover"]) == (4, 1, 2, 1)
    assert (s["segments"], s["segments_shorter_than_k"], s["windows"], s["anchors"]) == (4, 1, 9, 3)
    assert sorted(s["segment_lengths"]) == [6, 11, 12, 13]


def test_robot_chunk_is_the_base_sample_as_lerobot_train_presents_it(data, first):
    """Recompute one robot chunk through LeRobot's own factory (make_policy-style load + make_pre_post_processors
    from the checkpoint + lerobot-train's uint8 handling), independently of the converter's code path."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_prefflow.data.robot_chunks import seeded_noise

    out, _ = first
    df = table(out)
    cfg = PreTrainedConfig.from_pretrained(data / "base")
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(data / "base", config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(data / "base"))
    ds = LeRobotDataset("local/rollout_dagger", root=data / "dagger", return_uint8=True)
    loader = torch.utils.data.DataLoader(ds, batch_size=1, shuffle=False)
    want = {(0, 16): 3, (1, 2): 7}  # (episode, frame) -> row in the output
    for i, batch in enumerate(loader):
        key = (int(batch["episode_index"]), int(batch["frame_index"]))
        if key not in want:
            continue
        for cam in ds.meta.camera_keys:  # lerobot_train.py, before `preprocessor(batch)`
            if batch[cam].dtype == torch.uint8:
                batch[cam] = batch[cam].to(torch.float32) / 255.0
        with torch.no_grad():
            chunk = policy.predict_action_chunk(pre(batch), noise=seeded_noise([pair_seed(0, *key)], cfg.chunk_size, cfg.max_action_dim))
        expected = post(chunk[:, :K])[0].numpy()
        stored = col(df, ROBOT_CHUNK)[want[key]]
        np.testing.assert_allclose(stored, expected, rtol=1e-5, atol=1e-5)
        assert col(df, SOURCE_FRAME)[want[key]].item() == key[1]


def test_rerun_is_bit_identical_and_push_uploads_the_folder(data, first, monkeypatch):
    calls = []

    class RecorderApi:
        def create_repo(self, **kw):
            calls.append(("create_repo", kw))

        def upload_folder(self, **kw):
            files = {str(p.relative_to(kw["folder_path"])) for p in Path(kw["folder_path"]).rglob("*") if p.is_file()}
            calls.append(("upload_folder", {**kw, "files": files}))

        def create_tag(self, **kw):
            calls.append(("create_tag", kw))

    import huggingface_hub

    monkeypatch.setattr(huggingface_hub, "HfApi", RecorderApi)
    res = run(prefflow_pairs.parse_args(args(data, data / "out_rerun", "--output.push_to_hub=true")))
    assert_same_pairs(first[0], data / "out_rerun")
    assert [c[0] for c in calls] == ["create_repo", "upload_folder", "create_tag"]
    assert calls[0][1]["repo_type"] == "dataset" and calls[0][1]["repo_id"] == "local/pairs_test"
    assert {"README.md", "meta/info.json", "meta/stats.json"} <= calls[1][1]["files"]
    assert calls[2][1]["tag"].startswith("v3")
    assert res["url"].endswith("local/pairs_test")


def test_two_processes_match_one(data, first):
    out = data / "out_2proc"
    cmd = [str(BIN / "accelerate"), "launch", "--cpu", "--num_processes", "2", "--num_machines", "1",
           "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "lerobot_prefflow.scripts.prefflow_pairs",
           *args(data, out)]
    proc = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "prefflow-pairs summary" in proc.stdout
    assert_same_pairs(first[0], out)


def test_resume_after_kill_gives_exactly_the_uninterrupted_pairs(data, first):
    out = data / "out_killed"
    work = out.parent / f".{out.name}.prefflow-work"
    cmd = [str(BIN / "python"), "-m", "lerobot_prefflow.scripts.prefflow_pairs", *args(data, out)]
    proc = subprocess.run(cmd, env={**env(), KILL_AFTER_ENV: "1"}, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == -9  # SIGKILL after the first finished episode
    assert not out.exists()  # nothing that looks like a dataset
    assert sorted(p.name for p in (work / "units").glob("*.npz")) == ["takeover_ep000000.npz"]

    again = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "--resume" in again.stderr  # refuses to silently restart

    resumed = subprocess.run(cmd + ["--resume=true"], env=env(), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert not work.exists()
    assert_same_pairs(first[0], out)
    # The finished episode (5 windows) was kept: only episode 1's 4 windows were sampled by the resumed run.
    assert re.search(r"robot-chunk sampling\s+4 windows in", resumed.stdout), resumed.stdout


def test_lerobot_train_trains_on_the_output(data, first, tmp_path):
    out_dir = tmp_path / "train"
    cmd = [str(BIN / "lerobot-train"), "--policy.type=prefflow", f"--policy.base_path={data / 'base'}",
           "--dataset.repo_id=local/pairs_test", f"--dataset.root={first[0]}", "--policy.device=cpu",
           "--policy.push_to_hub=false", "--trackio.enable=false", "--num_workers=0", "--steps=3", "--batch_size=8",
           f"--output_dir={out_dir}", "--save_freq=3"]
    proc = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = out_dir / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "config.json").is_file()
    assert json.loads((ckpt / "config.json").read_text())["type"] == "prefflow"


# ------------------------------------------------------------------------------------------------------------------
# Other layouts and bad input
# ------------------------------------------------------------------------------------------------------------------
def test_hil_serl_dataset(data, tmp_path):
    write_takeover_dataset(tmp_path / "hil", [[F] * 2 + [T] * 11, [T] * 4], layout="hil_serl",
                           repo_id="local/hil_serl", use_videos=False)
    res = run(prefflow_pairs.parse_args([
        "--takeovers.repo_id=local/hil_serl", f"--takeovers.root={tmp_path / 'hil'}", f"--policy.path={data / 'base'}",
        "--policy.device=cpu", "--output.repo_id=local/pairs_hil", f"--output.root={tmp_path / 'out'}",
        "--progress=false"]))
    df = table(tmp_path / "out")
    assert col(df, SOURCE_FRAME).reshape(-1).tolist() == [2, 3]
    assert res["stats"]["anchors"] == 0
    info = json.loads((tmp_path / "out" / "meta" / "info.json").read_text())
    assert info["features"][CAMS[0]]["dtype"] == "image"  # stored like the source
    assert "complementary_info.is_intervention" not in info["features"]


def run_cli(argv) -> tuple[int, str]:
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = prefflow_pairs.main(argv)
    return code, err.getvalue()


def test_no_intervention_key_lists_the_columns(data, tmp_path):
    code, err = run_cli(["--takeovers.repo_id=local/demos_test", f"--takeovers.root={data / 'demos'}",
                         f"--policy.path={data / 'base'}", "--output.repo_id=x/y", f"--output.root={tmp_path / 'o'}"])
    assert code == 2
    assert "--takeovers.intervention_key=" in err and "observation.state" in err and "intervention" in err
    # Naming a column that is not there lists the columns too.
    code, err = run_cli(["--takeovers.repo_id=local/demos_test", f"--takeovers.root={data / 'demos'}",
                         "--takeovers.intervention_key=human", f"--policy.path={data / 'base'}",
                         "--output.repo_id=x/y", f"--output.root={tmp_path / 'o'}"])
    assert code == 2 and "no `human` column" in err and "action" in err
    assert not (tmp_path / "o").exists()


def test_no_complete_window_prints_histogram_and_k(data, tmp_path):
    code, err = run_cli(args(data, tmp_path / "o", "--scored_steps=14"))
    assert code == 2 and "K=14" in err and "len" in err and "(< 14 frames: no window)" in err
    assert not (tmp_path / "o").exists() and not (tmp_path / ".o.prefflow-work").exists()


def test_base_that_cannot_take_the_data(data, tmp_path):
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint

    other = write_pi05_small_checkpoint(tmp_path / "base5", ["observation.images.side"], 10, 5, image_size=32)
    code, err = run_cli([a for a in args(data, tmp_path / "o") if not a.startswith("--policy.path")]
                        + [f"--policy.path={other}"])
    assert code == 2 and "action dimension is (4,)" in err and "(5,)" in err and "observation.images.side" in err
    code, err = run_cli(args(data, tmp_path / "o", "--policy.fps=15"))
    assert code == 2 and "30 fps" in err and "15 fps" in err


def test_existing_output_is_refused(data, first):
    code, err = run_cli(args(data, first[0]))
    assert code == 2 and "already exists" in err and "--overwrite" in err
    code, err = run_cli(args(data, data / "dagger"))  # never write over an input
    assert code == 2


def test_unreadable_frame_names_episode_and_frame(data, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(data / "dagger", broken)
    for mp4 in broken.rglob("*.mp4"):
        mp4.write_bytes(mp4.read_bytes()[:200])
    code, err = run_cli([a.replace(str(data / "dagger"), str(broken)) for a in args(data, tmp_path / "o")])
    assert code == 2 and "frame 3 of episode 0" in err, err


def test_help_lists_the_flags(capsys):
    with pytest.raises(SystemExit):
        prefflow_pairs.parse_args(["--help"])
    text = capsys.readouterr().out
    for flag in ("--takeovers.repo_id", "--takeovers.intervention_key", "--demos.stride", "--policy.path",
                 "--output.push_to_hub", "--resume", "--overwrite", "--scored_steps"):
        assert flag in text


# ------------------------------------------------------------------------------------------------------------------
# The executed window (--scored_offset) and joins (--takeovers.segments_file, --takeovers.max_state_step)
# ------------------------------------------------------------------------------------------------------------------
def test_scored_offset_pairs_the_executed_actions_with_the_same_steps_of_the_base_sample(data, first, tmp_path):
    from lerobot_prefflow.data.schema import pairs_offset

    d = 2
    out = tmp_path / "offset"
    res = run(prefflow_pairs.parse_args(args(data, out, f"--scored_offset={d}")))
    df = table(out)
    role = col(df, ROLE).reshape(-1)
    ep, fr = col(df, SOURCE_EPISODE).reshape(-1), col(df, SOURCE_FRAME).reshape(-1)
    pairs = role == 1.0
    # windows need d + K = 12 flagged frames: [3, 15) of episode 0 and [0, 13) of episode 1
    assert list(zip(ep[pairs].tolist(), fr[pairs].tolist(), strict=True)) == [(0, 3), (1, 0), (1, 1)]
    assert list(zip(ep[~pairs].tolist(), fr[~pairs].tolist(), strict=True)) == [(0, 0)]  # demo 0 has 12 frames
    human = col(df, HUMAN_CHUNK)
    frames = fr[:, None] + d + np.arange(K)[None]  # the actions executed from frame s + d
    expected = (ep[:, None, None] + frames[..., None] / 1000 + np.arange(4)[None, None] / 10).astype(np.float32)
    assert np.array_equal(human, expected)
    # Same seed, same observation: base steps [d, d + K) overlap the offset-0 run's steps [0, K) on [d, K).
    ref = table(first[0])
    ref_key = list(zip(col(ref, SOURCE_EPISODE).reshape(-1).tolist(), col(ref, SOURCE_FRAME).reshape(-1).tolist(),
                       col(ref, ROLE).reshape(-1).tolist(), strict=True))
    for row in np.flatnonzero(pairs):
        old = ref_key.index((int(ep[row]), int(fr[row]), 1.0))
        np.testing.assert_allclose(col(df, ROBOT_CHUNK)[row][:K - d], col(ref, ROBOT_CHUNK)[old][d:], atol=1e-5)
    assert pairs_offset(out) == d and res["stats"]["windows"] == 3
    # lerobot-train builds the policy with the dataset's metadata: a scorer for another window is refused
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

    meta = LeRobotDatasetMetadata("local/pairs_test", root=out)
    with pytest.raises(ValueError, match=f"--policy.scored_offset={d}"):
        PrefflowPolicy(PrefflowConfig(base_path=str(data / "base"), device="cpu", push_to_hub=False), dataset_meta=meta)
    PrefflowPolicy(PrefflowConfig(base_path=str(data / "base"), device="cpu", push_to_hub=False, scored_offset=d),
                   dataset_meta=meta)


@pytest.fixture(scope="module")
def joined(tmp_path_factory):
    """Episode 0: one run of 25 flagged frames [2, 27) that is two corrections joined at frame 14 (the state jumps
    there by 0.05, against steps of 0.001); a jump at frame 1 lies in autonomous frames. Episode 1: 12 frames,
    no join."""
    d = tmp_path_factory.mktemp("joined")
    states = [np.cumsum(np.full((29, 10), 0.001), axis=0), np.cumsum(np.full((12, 10), 0.001), axis=0)]
    states[0][14:, 3] += 0.05
    states[0][1:, 0] += 0.05
    write_takeover_dataset(d / "joined", [[F] * 2 + [T] * 25 + [F] * 2, [T] * 12], repo_id="local/rollout_joined",
                           states_per_episode=states, use_videos=False)
    return d / "joined"


def joined_args(data, joined, out, *extra):
    return ["--takeovers.repo_id=local/rollout_joined", f"--takeovers.root={joined}", f"--policy.path={data / 'base'}",
            "--policy.device=cpu", "--output.repo_id=local/pairs_joined", f"--output.root={out}", "--progress=false",
            *extra]


def windows_of(out: Path) -> list[tuple[int, int]]:
    df = table(out)
    return list(zip(col(df, SOURCE_EPISODE).reshape(-1).tolist(), col(df, SOURCE_FRAME).reshape(-1).tolist(),
                    strict=True))


UNSPLIT = [(0, s) for s in range(2, 18)] + [(1, 0), (1, 1), (1, 2)]
SPLIT = [(0, 2), (0, 3), (0, 4), (0, 14), (0, 15), (0, 16), (0, 17), (1, 0), (1, 1), (1, 2)]


def test_joins_are_split_by_state_jumps_and_by_a_segments_file(data, joined, tmp_path):
    res = run(prefflow_pairs.parse_args(joined_args(data, joined, tmp_path / "plain")))
    assert windows_of(tmp_path / "plain") == UNSPLIT and res["stats"]["joins_split"] == 0
    res = run(prefflow_pairs.parse_args(joined_args(data, joined, tmp_path / "jumps",
                                                    "--takeovers.max_state_step=0.01")))
    assert windows_of(tmp_path / "jumps") == SPLIT
    assert (res["stats"]["joins_from_state_jumps"], res["stats"]["segment_lengths"]) == (1, [12, 13, 12])
    sidecar = tmp_path / "segments.jsonl"
    sidecar.write_text('{"episode": 0, "cuts": [14]}\n')
    res = run(prefflow_pairs.parse_args(joined_args(data, joined, tmp_path / "file",
                                                    f"--takeovers.segments_file={sidecar}")))
    assert windows_of(tmp_path / "file") == SPLIT and res["stats"]["joins_from_segments_file"] == 1
    plan = json.loads((tmp_path / "file" / "meta" / "prefflow_pairs.json").read_text())["plan"]
    assert plan["cuts"] == {"0": [14]} and plan["segments_file"] == str(sidecar)
    # Only the dims that cannot jump in one control step: dim 3 alone sees the join, dim 0 alone does not.
    res = run(prefflow_pairs.parse_args(joined_args(data, joined, tmp_path / "dims", "--takeovers.max_state_step=0.01",
                                                    "--takeovers.state_step_dims=[0]")))
    assert res["stats"]["joins_split"] == 0


def test_bad_join_options_are_refused(data, joined, tmp_path):
    code, err = run_cli(joined_args(data, joined, tmp_path / "o", "--takeovers.max_state_step=0"))
    assert code == 2 and "max_state_step` must be > 0" in err
    code, err = run_cli(joined_args(data, joined, tmp_path / "o", f"--takeovers.segments_file={tmp_path / 'no'}"))
    assert code == 2 and "does not exist" in err
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"frame": 3}\n')
    code, err = run_cli(joined_args(data, joined, tmp_path / "o", f"--takeovers.segments_file={bad}"))
    assert code == 2 and '"cuts"' in err


def test_takeovers_and_demos_with_another_action_space_of_the_same_size_are_refused(data, tmp_path):
    import shutil as sh

    other = tmp_path / "demos_renamed"
    sh.copytree(data / "demos", other)
    info = json.loads((other / "meta" / "info.json").read_text())
    info["features"]["action"]["names"] = ["x.pos", "y.pos", "z.pos", "yaw.pos"]
    (other / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    code, err = run_cli([a.replace(str(data / "demos"), str(other)) for a in args(data, tmp_path / "o")])
    assert code == 2 and "another action/state space" in err and "yaw.pos" in err


def test_a_base_trained_on_another_action_space_of_the_same_size_is_refused(data, tmp_path):
    import shutil as sh

    other = tmp_path / "base_ee"
    sh.copytree(data / "base", other)
    config = json.loads((other / "config.json").read_text())
    config["action_feature_names"] = ["delta_x", "delta_y", "delta_z", "gripper"]  # as lerobot-train records it
    (other / "config.json").write_text(json.dumps(config, indent=4))
    code, err = run_cli([a for a in args(data, tmp_path / "o") if not a.startswith("--policy.path")]
                        + [f"--policy.path={other}"])
    assert code == 2 and "another action space" in err and "delta_x" in err and "joint_0.pos" in err
    assert not (tmp_path / "o").exists()
