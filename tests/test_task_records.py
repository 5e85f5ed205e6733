"""A finished task's results recorded beside the report, so a run whose workdir is gone rebuilds only the others."""

from __future__ import annotations

import dataclasses
import json
import shutil

from lerobot_prefflow.experiments import bench
from lerobot_prefflow.experiments.presets import PRESETS
from lerobot_prefflow.experiments.task_records import load_task_record, record_path, save_task_record

TOY = dataclasses.replace(PRESETS["toy"], tasks=("usb", "sata"))


def test_a_record_keeps_the_results_its_stages_and_videos_and_is_read_only_for_the_same_preset(tmp_path):
    workdir, docs = tmp_path / "work", tmp_path / "docs"
    video = workdir / "videos" / "usb_guided.mp4"
    video.parent.mkdir(parents=True)
    video.write_bytes(b"mp4")
    result = {"methods": {"frozen": {"successes": 3, "episodes": 4, "outcomes": [[400000, True]]}},
              "videos": [str(video)]}
    stages = {str(workdir / "usb" / "demos"): {"stage": "demos", "seconds": 2.5, "cached": False},
              str(workdir / "sata" / "demos"): {"stage": "demos", "seconds": 9.0, "cached": False}}
    path = save_task_record(docs, TOY, "usb", result, stages, workdir)
    assert path == record_path(docs, "usb") == docs / "tasks" / "usb.json"
    record = load_task_record(docs, TOY, "usb")
    assert record["result"]["methods"] == result["methods"]
    assert record["result"]["videos"] == ["videos/usb_guided.mp4"]  # copied, named relative to docs
    assert (docs / "videos" / "usb_guided.mp4").read_bytes() == b"mp4"
    assert list(record["stage_seconds"]) == [str(workdir / "usb" / "demos")]  # only this task's stages
    assert set(record["code"]) == {"git_commit", "git_dirty"}
    # a run of one task reuses it; another training seed or another setting does not
    assert load_task_record(docs, dataclasses.replace(TOY, tasks=("usb",)), "usb") is not None
    assert load_task_record(docs, dataclasses.replace(TOY, training_seeds=(1,)), "usb") is None
    assert load_task_record(docs, dataclasses.replace(TOY, val_episodes=TOY.val_episodes + 1), "usb") is None
    assert load_task_record(docs, TOY, "sata") is None
    # a record written before a setting existed ran with its default: still this preset's, unless the setting moved
    old = json.loads(path.read_text())
    del old["preset"]["base_overrides"]
    path.write_text(json.dumps(old))
    assert load_task_record(docs, TOY, "usb") is not None
    assert load_task_record(docs, dataclasses.replace(TOY, base_overrides=("policy.vision_width=64",)), "usb") is None
    record_path(docs, "sata").write_text("{ torn")  # an unreadable record is rebuilt, not an error
    assert load_task_record(docs, TOY, "sata") is None


def test_a_run_whose_workdir_is_gone_rebuilds_only_the_tasks_without_a_record(tmp_path, monkeypatch):
    built, reports = [], []

    def fake_run_task(b, task, until, measure_latency_now=True):
        built.append((task, b.preset.training_seeds))
        return {"methods": {"frozen": {"successes": len(task), "episodes": 10}}, "latency": {"base": {"median": 1}}}

    monkeypatch.setattr(bench, "run_task", fake_run_task)
    monkeypatch.setattr(bench, "write_report", lambda results, *paths: reports.append(results))
    workdir, docs = tmp_path / "work", tmp_path / "docs"
    bench.run_benchmark(TOY, workdir, docs, jobs=1)
    assert built == [("usb", (0,)), ("sata", (0,))]
    assert sorted(p.name for p in (docs / "tasks").iterdir()) == ["sata.json", "usb.json"]

    shutil.rmtree(workdir)  # a new machine: the stage caches are gone, the committed records are not
    record_path(docs, "sata").unlink()
    built.clear()
    bench.run_benchmark(TOY, workdir, docs, jobs=1)
    assert built == [("sata", (0,))]
    results = reports[-1]
    assert results["methods"]["frozen"] == {"usb": {"successes": 3, "episodes": 10},
                                            "sata": {"successes": 4, "episodes": 10}}
    assert results["task_records"]["usb"]["reused"] is True and results["task_records"]["sata"]["reused"] is False

    built.clear()  # another training seed has nothing recorded; a forced stage rebuilds despite the records
    bench.run_benchmark(dataclasses.replace(TOY, training_seeds=(1,)), workdir, docs, jobs=1)
    assert built == [("usb", (1,)), ("sata", (1,))]
    built.clear()
    bench.run_benchmark(TOY, workdir, docs, jobs=1, force=("evaluations",))
    assert built == [("usb", (0,)), ("sata", (0,))]
    built.clear()
    bench.run_benchmark(TOY, workdir, docs, jobs=1, stage="demos")  # a run stopped early writes no record
    assert built == [("usb", (0,)), ("sata", (0,))]
    assert json.loads(record_path(docs, "usb").read_text())["preset"]["training_seeds"] == [0]
