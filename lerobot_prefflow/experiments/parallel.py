"""`prefflow-bench --jobs`: tasks built in worker processes, the cores shared among the tasks still running."""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from .console import Console, output_to
from .presets import Preset
from .protocol import run_task
from .simulators import benchmark_class
from .task_records import save_task_record

logger = logging.getLogger("prefflow-bench")


def usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


_running_tasks = None  # in a `--jobs` worker: the shared count of tasks being built right now


def init_worker(running) -> None:
    global _running_tasks
    _running_tasks = running


def share_the_cores() -> int:
    """Give this worker an equal share of the cores among the tasks running now; returns its thread count.

    Called before every stage, so that the last task left running gets every core rather than its first share.
    """
    import torch

    running = max(1, _running_tasks.value) if _running_tasks is not None else 1
    threads = max(1, usable_cores() // running)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # for lerobot-train and the other subprocesses
        os.environ[var] = str(threads)
    torch.set_num_threads(threads)
    return threads


def build_task_in_worker(preset: Preset, workdir: Path, force: tuple[str, ...], task: str, until: str,
                         quiet: bool = False, docs: Path | None = None) -> dict:
    """One task's stages in a `--jobs` worker process; the results stay in the stage caches, and with `docs` the
    task's results are recorded there as soon as it finishes (`task_records.py`; the main process rewrites the record
    with the latency it measures once every worker is done).

    Many stages are small ops that a second thread barely speeds up: on 2 cores, two 300-step scorer trainings at one
    thread each took 38.0 s side by side against 58.3 s one after the other at two threads
    (benchmarks/parallel_scorers.py, docs/benchmarks.md). Base training gains nothing from it and loses nothing
    either (18.7 min for a base beside another task's stages, against 9.3 min alone).
    """
    # A spawned worker inherits "spawn" as its default start method; LeRobot's per-episode video encoding pool
    # would then re-import everything for every episode (3 s of recording became 130 s). Fork, as a plain run does.
    if "fork" in multiprocessing.get_all_start_methods():
        multiprocessing.set_start_method("fork", force=True)
    signal.signal(signal.SIGTERM, exit_on_signal)  # a stopped worker takes its lerobot-train child with it
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s [{task}] %(name)s: %(message)s", force=True)
    if _running_tasks is not None:
        with _running_tasks.get_lock():
            _running_tasks.value += 1
    console = Console(in_place=False) if quiet else None  # workers' lines interleave: no in-place updates
    try:
        with output_to(Path(workdir) / task / "worker.log") if quiet else contextlib.nullcontext():
            bench = benchmark_class(preset)(preset, workdir, force=force, before_stage=share_the_cores,
                                            console=console)
            result = run_task(bench, task, until, measure_latency_now=False)  # latency later, with the cores free
            if docs is not None:
                save_task_record(docs, preset, task, result, bench.stage_seconds, workdir)
        if console is not None:
            console.finish()
    finally:
        if _running_tasks is not None:
            with _running_tasks.get_lock():
                _running_tasks.value -= 1
    return bench.stage_seconds


def build_tasks_in_parallel(preset: Preset, workdir: Path, force: tuple[str, ...], until: str, jobs: int,
                            quiet: bool = False, tasks: list[str] | None = None, docs: Path | None = None) -> dict:
    """Build the stages of `tasks` (default: the preset's) in `jobs` worker processes (a task per worker at a time),
    recording each finished task's results in `docs` when given; returns what they built."""
    tasks = list(preset.tasks) if tasks is None else tasks
    context = multiprocessing.get_context("spawn")
    running = context.Value("i", 0)
    logger.info("building %d tasks in %d worker processes, the cores shared among the tasks running",
                len(tasks), jobs)
    built: dict[str, dict] = {}
    failures = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=init_worker,
                             initargs=(running,)) as pool:
        futures = {pool.submit(build_task_in_worker, preset, workdir, force, task, until, quiet, docs): task
                   for task in tasks}
        try:
            for future in as_completed(futures):
                try:
                    built.update(future.result())
                    logger.info("task %s: every stage built", futures[future])
                except Exception as err:  # the other tasks go on; their finished stages stay cached
                    failures.append(f"{futures[future]}: {err}")
        except BaseException:  # stopped (Ctrl-C, kill): stop the workers too rather than wait for their tasks
            pool.shutdown(wait=False, cancel_futures=True)
            for process in multiprocessing.active_children():
                process.terminate()
            raise
    if failures:
        raise RuntimeError("prefflow-bench: a task failed (finished stages are cached; rerun the same command to "
                           "resume):\n" + "\n".join(failures))
    return built


def exit_on_signal(signum, frame):
    raise SystemExit(128 + signum)
