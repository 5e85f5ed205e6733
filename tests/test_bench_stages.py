"""The benchmark's stage plumbing that the quick run does not pin down by itself."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lerobot_prefflow.experiments.pipeline import deploy_fingerprint, write_deployed_checkpoint
from lerobot_prefflow.experiments.stages import run_stage
from lerobot_prefflow.sim import tasks


def test_deployed_checkpoint_changes_only_the_flow_steps(tmp_path):
    trained = tmp_path / "base" / "train" / "pretrained_model"
    trained.mkdir(parents=True)
    (trained / "config.json").write_text(json.dumps({"type": "pi05_small", "num_inference_steps": 3, "chunk_size": 20}))
    (trained / "train_config.json").write_text(json.dumps({"policy": {"num_inference_steps": 3}, "steps": 1500}))
    (trained / "model.safetensors").write_bytes(b"weights")
    out = tmp_path / "deployed_base" / "model"
    write_deployed_checkpoint(trained, out, flow_steps=1)
    assert json.loads((out / "config.json").read_text()) == {"type": "pi05_small", "num_inference_steps": 1,
                                                            "chunk_size": 20}
    assert json.loads((out / "train_config.json").read_text()) == {"policy": {"num_inference_steps": 1}, "steps": 1500}
    assert (out / "model.safetensors").is_symlink() and (out / "model.safetensors").read_bytes() == b"weights"
    # The trained checkpoint itself is untouched.
    assert json.loads((trained / "config.json").read_text())["num_inference_steps"] == 3
    # Relative links: the whole workdir can move.
    moved = tmp_path.rename(tmp_path.with_name(tmp_path.name + "_moved"))
    assert (moved / "deployed_base" / "model" / "model.safetensors").read_bytes() == b"weights"


def test_deploy_bias_is_per_task_and_in_the_stage_keys(monkeypatch):
    split = tasks.get_split("deploy")
    base = np.asarray(split.port_estimate_bias)
    scales = dict(split.task_bias_scale)
    for task in tasks.TASKS:
        assert np.allclose(split.bias_for(task), scales.get(task, 1.0) * base)
    assert np.allclose(tasks.get_split("demo").bias_for("usb"), 0.0)
    # A changed deploy split gives takeovers and evaluations new cache keys, so stale episodes are never reused...
    before = {task: deploy_fingerprint(task) for task in tasks.TASKS}
    changed = dataclasses.replace(split, port_estimate_bias=tuple(2 * base))
    monkeypatch.setitem(tasks.SPLIT_SPECS, "deploy", changed)
    assert deploy_fingerprint("usb") != before["usb"]
    # ...but another task's bias multiple leaves this task's episodes, and so its cached stages, alone.
    other = dataclasses.replace(split, task_bias_scale=(*split.task_bias_scale, ("usb", 2.0)))
    monkeypatch.setitem(tasks.SPLIT_SPECS, "deploy", other)
    assert deploy_fingerprint("usb") != before["usb"]
    assert all(deploy_fingerprint(t) == before[t] for t in tasks.TASKS if t != "usb")


def test_a_stage_is_skipped_only_for_the_same_inputs(tmp_path):
    calls = []

    def build(tmp):
        calls.append(tmp)
        (tmp / "out.txt").write_text("done")
        return {"n": len(calls)}

    first = run_stage("s", tmp_path / "s", {"a": 1}, build)
    again = run_stage("s", tmp_path / "s", {"a": 1}, build)
    changed = run_stage("s", tmp_path / "s", {"a": 2}, build)
    assert (first.skipped, again.skipped, changed.skipped) == (False, True, False)
    assert len(calls) == 2 and changed.info["n"] == 2
    assert not (tmp_path / "s.partial").exists()


def test_an_interrupted_stage_leaves_no_result_that_looks_complete(tmp_path):
    def crash(tmp):
        (tmp / "half.txt").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage("s", tmp_path / "s", {"a": 1}, crash)
    assert not (tmp_path / "s" / "stage.json").exists()
    resumed = run_stage("s", tmp_path / "s", {"a": 1}, lambda tmp: {"ok": True})
    assert not resumed.skipped and resumed.info["ok"] and not (tmp_path / "s" / "half.txt").exists()


def test_seed_flag_sets_the_training_seed_and_its_own_workdir(tmp_path, monkeypatch, capsys):
    from lerobot_prefflow.experiments import bench
    from lerobot_prefflow.scripts import prefflow_bench

    monkeypatch.chdir(tmp_path)
    seen = {}

    def fake_run_task(b, task, until):
        seen.update(seeds=b.preset.training_seeds, workdir=b.workdir, until=until)
        return {}

    monkeypatch.setattr(bench, "run_task", fake_run_task)
    assert prefflow_bench.main(["--preset=toy", "--seed=3", "--stage=demos"]) == 0
    assert seen == {"seeds": (3,), "workdir": (tmp_path / "outputs" / "bench" / "toy_seed3").resolve(),
                    "until": "demos"}
    with pytest.raises(SystemExit) as exc:
        prefflow_bench.main(["--preset=toy", "--seed=-1"])
    assert exc.value.code == 2
    assert "--seed -1" in capsys.readouterr().err


def test_jobs_build_tasks_in_worker_processes_then_read_them_from_the_cache(tmp_path):
    from lerobot_prefflow.scripts import prefflow_bench

    args = ["--preset=toy", "--tasks=usb,sata", "--jobs=2", "--stage=demos", f"--workdir={tmp_path}"]
    assert prefflow_bench.main(args) == 0
    for task in ("usb", "sata"):
        record = json.loads((tmp_path / task / "demos" / "stage.json").read_text())
        assert record["info"]["episodes"] == 4
    assert prefflow_bench.main(args) == 0  # the second run builds nothing
    runs = [json.loads(line) for line in (tmp_path / "invocations.jsonl").read_text().splitlines()]
    assert [(r["jobs"], r["stages_built"]) for r in runs] == [(2, 2), (2, 0)]
    assert all(r["wall_seconds"] > 0 for r in runs)


def test_a_worker_records_video_with_forked_encoders_and_shares_the_cores_among_running_tasks(tmp_path,
                                                                                               monkeypatch):
    """A spawned worker would otherwise hand "spawn" to LeRobot's per-episode encoding pools (re-importing all)."""
    import multiprocessing
    import os
    import signal

    import torch

    from lerobot_prefflow.experiments import parallel
    from lerobot_prefflow.experiments.presets import PRESETS

    seen = {}

    def fake_run_task(b, task, until, measure_latency_now=True):
        seen.update(start=multiprocessing.get_start_method(), running=parallel._running_tasks.value,
                    latency=measure_latency_now, task=task, threads=b.before_stage())
        return {}

    monkeypatch.setattr(parallel, "run_task", fake_run_task)
    monkeypatch.setattr(parallel, "usable_cores", lambda: 4)
    monkeypatch.setattr(multiprocessing, "set_start_method", lambda method, force=False: seen.update(set=method))
    monkeypatch.setattr(multiprocessing, "get_start_method", lambda: seen.get("set"))
    before, handler = torch.get_num_threads(), signal.getsignal(signal.SIGTERM)
    monkeypatch.setenv("OMP_NUM_THREADS", "")
    running = multiprocessing.get_context("spawn").Value("i", 1)  # another task is being built
    try:
        parallel.init_worker(running)
        parallel.build_task_in_worker(PRESETS["toy"], tmp_path, (), "usb", "demos")
        assert signal.getsignal(signal.SIGTERM) is parallel.exit_on_signal
        assert running.value == 1  # this task counted itself in and out
        assert os.environ["OMP_NUM_THREADS"] == "2" and torch.get_num_threads() == 2
        running.value = 0  # the last task left running gets every core at its next stage
        assert parallel.share_the_cores() == 4 and os.environ["OMP_NUM_THREADS"] == "4"
    finally:
        parallel.init_worker(None)
        torch.set_num_threads(before)
        signal.signal(signal.SIGTERM, handler)
    assert seen == {"set": "fork", "start": "fork", "running": 2, "latency": False, "task": "usb", "threads": 2}


def test_a_stopped_parallel_run_records_its_wall_time_and_stops_its_workers(tmp_path):
    """`kill` on prefflow-bench: the workers and their lerobot-train children stop, the invocation is logged."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "lerobot_prefflow.scripts.prefflow_bench", "--preset=toy", "--tasks=usb,sata",
           "--jobs=2", "--stage=base", f"--workdir={tmp_path}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, HF_HUB_OFFLINE="1"))
    deadline = time.time() + 240
    while not all((tmp_path / t / "demos" / "stage.json").is_file() for t in ("usb", "sata")):
        assert proc.poll() is None and time.time() < deadline, "the demos stage never finished"
        time.sleep(0.5)
    while not any((tmp_path / t / "base.partial").is_dir() for t in ("usb", "sata")):  # inside lerobot-train
        assert time.time() < deadline
        time.sleep(0.2)
    time.sleep(2)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    runs = [json.loads(line) for line in (tmp_path / "invocations.jsonl").read_text().splitlines()]
    assert len(runs) == 1 and runs[0]["finished"] is False and runs[0]["stages_built"] == 2
    assert runs[0]["wall_seconds"] > 0
    time.sleep(1)
    leftover = subprocess.run(["pgrep", "-f", f"--output_dir={tmp_path}"], capture_output=True, text=True).stdout
    assert leftover == "", f"lerobot-train still running after the stop: {leftover}"
    assert not any((tmp_path / t / "base" / "stage.json").exists() for t in ("usb", "sata"))


def test_lerobot_train_runs_with_the_thread_count_it_is_given(tmp_path, monkeypatch):
    import subprocess

    from lerobot_prefflow.experiments import pipeline

    seen = []
    monkeypatch.setattr(subprocess, "run",
                        lambda cmd, **kw: seen.append(kw["env"]) or subprocess.CompletedProcess(cmd, 0))
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    pipeline.lerobot_train(tmp_path, tmp_path / "data", 10, 4, [], 0, "train", threads=pipeline.SCORER_THREADS)
    pipeline.lerobot_train(tmp_path, tmp_path / "data", 10, 4, [], 0, "train")
    assert seen[0]["OMP_NUM_THREADS"] == "1" and seen[0]["MKL_NUM_THREADS"] == "1"
    assert "OMP_NUM_THREADS" not in seen[1]  # the base and BC keep torch's default


def test_final_metrics_are_read_from_lerobot_trains_last_metrics_line(tmp_path):
    from lerobot_prefflow.experiments.pipeline import _last_metrics

    log = tmp_path / "train.log"
    log.write_text(
        "INFO 2026-12-15 07:56:30 ot_train.py:641 step:30 smpl:960 loss:0.509 lr:2.5e-04 pair_accuracy:0.934\n"
        "Training:  10%|█ 60/600\n"
        "INFO 2026-12-15 07:56:33 ot_train.py:641 step:60 smpl:2K loss:0.268 lr:3.0e-04 pair_accuracy:0.998\n")
    # The logger's "file.py:line" prefix is not a metric; "2K" is not a number and is skipped.
    assert _last_metrics(log) == {"step": 60.0, "loss": 0.268, "lr": 3.0e-04, "pair_accuracy": 0.998}


def _fake_rollout_waves(tmp_path, monkeypatch, success_of_seed):
    """A Benchmark whose rollout waves are stubbed: episode seeds succeed or fail by `success_of_seed`."""
    from lerobot_prefflow.experiments import pipeline
    from lerobot_prefflow.experiments.presets import PRESETS

    calls = []

    def takeovers(self, task, base, n_episodes=None, name="takeovers", max_takeovers=None, seed_offset=0,
                  require_takeover=True):
        calls.append((name, n_episodes, seed_offset))
        path = tmp_path / name
        (path / "dataset" / "meta").mkdir(parents=True)
        episodes = [{"success": success_of_seed(seed_offset + i)} for i in range(n_episodes)]
        (path / "dataset" / "meta" / "prefflow_takeovers.json").write_text(json.dumps({"per_episode": episodes}))
        return pipeline.StageResult(name, path, f"key-{name}", False, {"episodes": n_episodes})

    monkeypatch.setattr(pipeline.Benchmark, "takeovers", takeovers)
    bench = pipeline.Benchmark(PRESETS["paper"], tmp_path / "work")
    return bench, calls


def test_qgf_rolls_the_base_out_in_waves_until_fifty_have_failed(tmp_path, monkeypatch):
    # A base that fails one episode in five: wave 0 (100 episodes) gives 20 failures, so a second wave is sized
    # for the 30 missing ones with a 25 % margin and starts where wave 0's seeds ended.
    bench, calls = _fake_rollout_waves(tmp_path, monkeypatch, lambda seed: seed % 5 != 0)
    kept = bench.rollouts("usb", base=None)
    start = 50_000
    assert calls == [("rollouts", 100, start), ("rollouts_w1", 188, start + 100)]
    assert [len(failed) for _, failed in kept] == [20, 30]  # exactly the 50 the protocol asks for
    assert kept[1][1][:3] == [0, 5, 10]  # the first failures of wave 1, in seed order
    assert [wave.name for wave, _ in kept] == ["rollouts", "rollouts_w1"]


def test_qgf_rollouts_stop_at_the_cap_for_a_base_that_never_fails(tmp_path, monkeypatch):
    bench, calls = _fake_rollout_waves(tmp_path, monkeypatch, lambda seed: True)
    kept = bench.rollouts("usb", base=None)
    assert sum(n for _, n, _ in calls) == 500  # QGF_ROLLOUT_CAP_FACTOR x the 50 failures wanted
    assert [offset for _, _, offset in calls] == [50_000, 50_100]  # contiguous, disjoint seeds
    assert all(not failed for _, failed in kept)


def test_qgf_rollouts_are_one_wave_when_it_gives_enough_failures(tmp_path, monkeypatch):
    bench, calls = _fake_rollout_waves(tmp_path, monkeypatch, lambda seed: seed % 2 == 0)
    kept = bench.rollouts("usb", base=None)
    assert calls == [("rollouts", 100, 50_000)]  # the original stage, whose cache key is unchanged
    assert len(kept[0][1]) == 50
