"""`prefflow-bench`: the simulated reproduction of the paper, end to end (or up to one stage), resumably.

Every stage caches its output under the workdir and is skipped when its inputs are unchanged; rerunning after an
interruption resumes where it stopped. A finished task's results are also recorded beside the report
(`task_records.py`), so a rerun whose workdir is gone rebuilds only the tasks without a record. `run_benchmark`
builds the tasks (in worker processes with `jobs` > 1, see `parallel.py`), runs each task's protocol
(`protocol.py`), records the invocation's wall time and writes the report.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import signal
import time
from pathlib import Path

from .console import Console, output_to
from .parallel import build_tasks_in_parallel, exit_on_signal
from .presets import Preset
from .protocol import run_task
from .report import code_version, machine_description, write_report
from .simulators import benchmark_class
from .stages import STAGE_FILE
from .stats import wilson_interval
from .task_records import RECORDS, load_task_record, save_task_record

STAGES = ("demos", "base", "takeovers", "pairs", "scorers", "baselines", "evaluations", "report")
logger = logging.getLogger("prefflow-bench")


def stages_built_since(workdir: Path, tasks, since: float) -> int:
    """Stages of `tasks` whose result was written after `since` (a cached stage is read, never rewritten)."""
    return sum(1 for task in tasks for marker in (Path(workdir) / task).rglob(STAGE_FILE)
               if marker.stat().st_mtime >= since)


def record_invocation(workdir: Path, entry: dict) -> list[dict]:
    """Append this invocation's wall time to `workdir/invocations.jsonl`; returns every recorded invocation."""
    log = Path(workdir) / "invocations.jsonl"
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(json.dumps(entry) + "\n")
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def aggregate(preset: Preset, per_task: dict[str, dict]) -> dict:
    tasks = list(per_task)
    methods: dict = {}
    for task, res in per_task.items():
        for key, value in res.get("methods", {}).items():
            methods.setdefault(key, {})[task] = value
    sizes = list(preset.data_sizes)
    curve = []
    for size in sizes:
        rates = [per_task[t].get("data_curve", {}).get(size) for t in tasks]
        curve.append(100 * sum(r["success_rate"] for r in rates) / len(rates) if all(rates) else None)
    grad = {}
    for task, res in per_task.items():
        for key, norms in res.get("grad_norms", {}).items():
            if key in ("prefflow", "no_cap@fixed", "no_zero@fixed", "pref_only@fixed"):
                grad.setdefault(key, {})[task] = norms
    # Latency is measured once, on the first task whose record has it (a worker's record has none).
    latency_task = next((t for t in tasks if per_task[t].get("latency")), tasks[0])
    first = per_task[latency_task]
    return {
        "preset": preset.to_dict(), "tasks": tasks, "machine": machine_description(), "code": code_version(),
        "methods": methods,
        "chosen_lambda": {t: per_task[t].get("chosen_lambda") for t in tasks},
        "adjusted_lambda": {t: per_task[t].get("adjusted_lambda") for t in tasks},
        "validation_sweeps": {t: per_task[t].get("validation_sweep") for t in tasks},
        "constant_correction": {t: per_task[t].get("constant_correction") for t in tasks},
        "bc_choice": {t: per_task[t].get("bc_choice") for t in tasks},
        "tuning": {t: per_task[t].get("tuning") for t in tasks},
        "posthoc_lambda": {t: per_task[t].get("posthoc_lambda") for t in tasks},
        "data_curve": {"sizes": sizes, "mean_success": curve}, "grad_norms": grad,
        "latency": first.get("latency", {}), "latency_task": latency_task,
        "videos": [v for t in tasks for v in per_task[t].get("videos", [])],
        "data": {t: per_task[t].get("data", {}) for t in tasks},
        "shipped_bases": {t: per_task[t]["shipped_base"] for t in tasks if "shipped_base" in per_task[t]},
    }


def compute_summary(stage_seconds: dict[str, dict]) -> dict:
    """Seconds per stage kind over every stage the run used, as recorded when each was built."""
    kinds: dict[str, dict] = {}
    for record in stage_seconds.values():
        kind = kinds.setdefault(record["stage"], {"stages": 0, "seconds": 0.0, "built_now": 0})
        kind["stages"] += 1
        kind["seconds"] += record["seconds"] or 0.0
        kind["built_now"] += not record["cached"]
    return {"per_stage": kinds, "total_seconds": sum(k["seconds"] for k in kinds.values())}


def run_benchmark(preset: Preset, workdir: Path, docs: Path, *, stage: str = "report", jobs: int = 1,
                  force: tuple[str, ...] = (), command: str = "prefflow-bench",
                  console: Console | None = None) -> Path | None:
    """Build every stage up to `stage` for the preset's tasks; after the evaluations, write the report into `docs`.

    With a `console`, the terminal gets a line per task and stage kind and everything else goes to log files
    (`<workdir>/bench.log`, each stage's `stage.log`). Returns the report's path (None when stopped before the
    evaluations).
    """
    workdir, docs = Path(workdir), Path(docs)

    def logged():  # the run's own output (everything but the console's lines) in bench.log
        return output_to(workdir / "bench.log") if console is not None else contextlib.nullcontext()

    until = "evaluations" if stage == "report" else stage
    started = time.time()
    previous_handler = signal.signal(signal.SIGTERM, exit_on_signal)  # `kill` ends the run via `finally`
    finished = False
    try:
        # Tasks whose results a finished run recorded beside the report are not rebuilt (their workdir may be gone).
        # A forced stage rebuilds its task and replaces the record (else the next run would read the old results).
        records_dir = docs if until == "evaluations" else None
        recorded = {t: r for t in preset.tasks
                    if records_dir and not force and (r := load_task_record(docs, preset, t))}
        if recorded and console is not None:
            console.print(f"recorded:  {', '.join(recorded)} (results in {docs / RECORDS}; not rebuilt — delete a "
                          "task's record to rebuild it)")
        to_build = [t for t in preset.tasks if t not in recorded]
        built_by_workers: dict[str, dict] = {}
        if jobs > 1 and to_build:
            built_by_workers = build_tasks_in_parallel(preset, workdir, force, until, min(jobs, len(to_build)),
                                                       quiet=console is not None, tasks=to_build, docs=records_dir)
            force = ()  # the workers rebuilt the forced stages; below every stage is read from its cache
        # After workers (who reported their stages), every stage is read from the cache silently.
        bench = benchmark_class(preset)(preset, workdir, force=force, console=None if jobs > 1 else console)
        per_task = {}
        with logged():
            for task in preset.tasks:
                if task in recorded:
                    per_task[task] = recorded[task]["result"]
                    bench.stage_seconds.update(recorded[task]["stage_seconds"])
                    continue
                logger.info("=== task %s ===", task)
                per_task[task] = run_task(bench, task, until)
                if records_dir is not None:
                    save_task_record(docs, preset, task, per_task[task],
                                     {**bench.stage_seconds, **built_by_workers}, workdir)
        for path, record in built_by_workers.items():
            bench.stage_seconds[path] = record
        finished = True
        if console is not None:
            console.finish()
    finally:  # an interrupted invocation is recorded too, so that the wall clock of a resumed run adds up
        invocations = record_invocation(workdir, {
            "command": command, **code_version(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(started)), "jobs": jobs,
            "wall_seconds": round(time.time() - started, 1),
            "stages_built": stages_built_since(workdir, preset.tasks, started),
            "finished": finished})
        signal.signal(signal.SIGTERM, previous_handler)
    if stage not in ("evaluations", "report"):
        logger.info("stopped after stage %s; outputs in %s", stage, workdir)
        return None
    results = aggregate(preset, per_task)
    results["task_records"] = {  # which commit produced each task's numbers
        t: {"reused": t in recorded, **(recorded[t]["code"] if t in recorded else code_version())}
        for t in preset.tasks}
    results["compute"] = compute_summary(bench.stage_seconds)
    results["compute"]["invocations"] = [i for i in invocations  # the ones that cost time
                                         if i["stages_built"] or not i.get("finished", True)]
    (docs / "videos").mkdir(parents=True, exist_ok=True)
    copied = []
    for video in results["videos"]:  # small mp4s, kept beside the results so they can be committed
        if not Path(video).is_absolute():  # a task record's, copied there when it was written
            copied.append(video)
            continue
        target = docs / "videos" / Path(video).name
        shutil.copy(video, target)
        copied.append(target.relative_to(docs).as_posix())  # relative to the results folder
    results["videos"] = copied
    with logged():
        write_report(results, docs / "results.md", docs / "results.json", docs / "figures", command)
    return docs / "results.md"


TABLE_I = {"frozen": "Frozen base", "constant": "Constant correction", "shuffled_context": "Shuffled context",
           "interv_bc": "Intervention BC", "qgf": "QGF", "flowdagger": "FlowDAgger", "posthoc": "Post-hoc step",
           "prefflow": "PreferenceFlow", "rerank5": "PreferenceFlow, rerank 5"}


def summary_lines(results: dict) -> list[str]:
    """Table I as the terminal shows it at the end of a run: success and 95 % Wilson interval per task and method."""
    tasks, methods = results["tasks"], results["methods"]
    lines = [f"  {'method':<26}" + "".join(f"{t:>22}" for t in tasks)]
    for key, label in TABLE_I.items():
        if key not in methods:
            continue
        cells = []
        for task in tasks:
            info = methods[key].get(task)
            if not info:
                cells.append(f"{'—':>22}")
                continue
            k, n = int(info["successes"]), int(info["episodes"])
            lo, hi = wilson_interval(k, n)
            cells.append(f"{f'{k}/{n} [{100 * lo:.0f}, {100 * hi:.0f}] %':>22}")
        lines.append(f"  {label:<26}" + "".join(cells))
    return lines
