"""`prefflow-bench`: run the simulated reproduction of the paper end to end (or one stage), resumably.

    prefflow-bench --preset=quick                 # minutes: every stage and table at toy sizes
    prefflow-bench --preset=paper                 # the paper's protocol on the four simulated tasks
    prefflow-bench --preset=paper --tasks=usb --stage=base   # one stage alone (its inputs are built if missing)
    prefflow-bench --preset=paper --jobs=1        # one task after the other (default: tasks in parallel, a
                                                  # process each with an equal share of the cores)

Every stage caches its output under `--workdir` and is skipped when its inputs are unchanged; rerunning after an
interruption resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import shutil
import signal
import statistics
import sys
import time
from pathlib import Path

from lerobot_prefflow.sim.tasks import TASKS

from .pipeline import SCORER_VARIANTS, Benchmark, episodes_for_data_size
from .stages import STAGE_FILE
from .presets import PRESETS, Preset
from .report import machine_description, write_report

STAGES = ("demos", "base", "takeovers", "pairs", "scorers", "baselines", "evaluations", "report")
logger = logging.getLogger("prefflow-bench")


def choose_lambda(bench: Benchmark, task: str, model, label: str, grid: list[float], extra: dict | None = None):
    """Best validation success over `grid` (ties → the smaller λ, the more conservative choice)."""
    p = bench.preset
    scores = []
    for lam in grid:
        res = bench.evaluate(task, model, f"{label}_val", "validation", p.val_episodes,
                             {"guidance_weight": lam, **(extra or {})})
        scores.append((res.info["success_rate"], -lam, lam))
    best = max(scores)
    return best[2], {lam: s for s, _, lam in scores}


def run_task(bench: Benchmark, task: str, until: str, measure_latency_now: bool = True) -> dict:
    p = bench.preset
    seed = p.training_seeds[0]
    out: dict = {"methods": {}, "grad_norms": {}, "data": {}}
    demos = bench.demos(task)
    if until == "demos":
        return out
    base = bench.deployed_base(task, bench.base(task, demos))
    if until == "base":
        return out
    takeovers = bench.takeovers(task, base)
    out["data"] = {"demos": demos.info.get("episodes"), "takeover_episodes": takeovers.info.get("episodes"),
                   "takeover_seconds": takeovers.info.get("takeover_seconds_per_episode"),
                   "base_success_with_takeovers": 100 * takeovers.info.get("success_rate", 0.0)}
    if until == "takeovers":
        return out
    pairs = bench.pairs(task, base, takeovers, demos)
    out["data"].update(pairs=pairs.info.get("pairs"), anchors=pairs.info.get("anchors"))
    if until == "pairs":
        return out
    variants = SCORER_VARIANTS if p.ablations else {"full": SCORER_VARIANTS["full"]}
    scorers = {v: bench.scorer(task, base, pairs, v, seed) for v in variants}
    subsets = {}
    for n in p.data_sizes:
        if 0 < n < p.takeover_episodes:
            subsets[n] = bench.scorer(task, base, pairs, "full", seed,
                                      episodes=episodes_for_data_size(pairs.path / "dataset", n), label=f"data{n}")
    if until == "scorers":
        return out
    bc = bench.intervention_bc(task, base, takeovers, demos, seed)
    qgf = bench.qgf(task, base, demos, seed)
    out["data"].update(qgf_rollouts=qgf.info.get("rollout_episodes"),
                       qgf_failed_rollouts=qgf.info.get("failed_rollouts_used"))
    if until == "baselines":
        return out

    # Evaluations: λ chosen on validation seeds, numbers reported on evaluation seeds.
    grid = list(p.guidance_grid)
    n = p.eval_episodes
    m = out["methods"]

    def report(key: str, model, overrides: dict | None = None, label: str | None = None) -> dict:
        res = bench.evaluate(task, model, label or key, "evaluation", n, overrides)
        m[key] = res.info
        grad = json.loads((res.path / "result.json").read_text()).get("grad_norm_per_flow_step")
        if grad:
            out["grad_norms"].setdefault(key, grad)
        return res.info

    report("frozen", base)
    report("interv_bc", bc)
    lam_qgf, _ = choose_lambda(bench, task, qgf, "qgf", grid)
    report("qgf", qgf, {"guidance_weight": lam_qgf})
    lam, sweep = choose_lambda(bench, task, scorers["full"], "prefflow", grid)
    out["chosen_lambda"] = lam
    out["validation_sweep"] = sweep
    report("prefflow", scorers["full"], {"guidance_weight": lam})
    for variant in ("no_cap", "no_zero", "pref_only") if p.ablations else ():
        report(f"{variant}@fixed", scorers[variant], {"guidance_weight": lam}, label=f"{variant}_fixed")
        lam_v, _ = choose_lambda(bench, task, scorers[variant], variant, [g for g in grid if g <= lam])
        out.setdefault("adjusted_lambda", {})[variant] = lam_v
        if lam_v == lam:  # the same scorer, λ and seeds as the fixed row: reuse it rather than rerun it
            m[f"{variant}@adjusted"] = m[f"{variant}@fixed"]
        else:
            report(f"{variant}@adjusted", scorers[variant], {"guidance_weight": lam_v}, label=f"{variant}_adjusted")
    for variant in ("temporal_sa", "random_labels", "prefix_embeddings") if p.ablations else ():
        report(variant, scorers[variant], {"guidance_weight": lam})
    if p.ablations:
        report("rerank5", scorers["full"], {"inference_mode": "rerank", "rerank_candidates": 5})
    curve = {}
    for size in p.data_sizes:
        if size == 0:
            curve[size] = m["frozen"]
        elif size >= p.takeover_episodes:
            curve[size] = m["prefflow"]
        else:
            curve[size] = report(f"data{size}", subsets[size], {"guidance_weight": lam})
    out["data_curve"] = curve
    if measure_latency_now:
        out["latency"] = measure_latency(bench, task, scorers["full"], lam)
    out["videos"] = record_videos(bench, task, base, scorers["full"], lam)
    return out


def measure_latency(bench: Benchmark, task: str, scorer, lam: float) -> dict:
    """Chunk latency of base / guided / rerank modes on one real observation, measured in this run."""
    import numpy as np
    import torch

    from lerobot.envs import preprocess_observation

    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.takeovers import LeRobotPolicyAdapter, env_config_for

    p = bench.preset
    env = make_env(task, "deploy", p.image_size, p.episode_length)
    try:
        obs, _ = env.reset(seed=0)
        adapter = LeRobotPolicyAdapter(scorer.path / "model", env_config_for(task, "deploy", p.image_size,
                                                                             p.episode_length))
        batch = preprocess_observation({"agent_pos": obs["agent_pos"][None],
                                        "pixels": {k: v[None] for k, v in obs["pixels"].items()}})
        batch["task"] = [env.unwrapped.task_description]
        batch = adapter.preprocessor(adapter.env_preprocessor(batch))
    finally:
        env.close()
    policy = adapter.policy
    timings = {}
    for mode in ("base", "guided", "rerank"):
        policy.config.inference_mode = mode
        policy.config.guidance_weight = lam
        samples = []
        for i in range(p.latency_repeats + 3):
            start = time.perf_counter()
            with torch.inference_mode():
                policy.predict_action_chunk(batch)
            if i >= 3:  # warm-up
                samples.append(1000 * (time.perf_counter() - start))
        timings[mode] = {"median_ms": statistics.median(samples), "p10_ms": float(np.percentile(samples, 10)),
                         "p90_ms": float(np.percentile(samples, 90)), "repeats": len(samples)}
    timings["guided_over_base"] = timings["guided"]["median_ms"] / timings["base"]["median_ms"]
    timings["rerank_over_base"] = timings["rerank"]["median_ms"] / timings["base"]["median_ms"]
    return timings


def record_videos(bench: Benchmark, task: str, base, scorer, lam: float) -> list[str]:
    """Frozen and guided rollouts of the same evaluation seed, saved as mp4."""
    from lerobot_prefflow.sim.recording import make_env, save_video, tile
    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.takeovers import GateConfig, LeRobotPolicyAdapter, env_config_for, run_takeover_episode

    p = bench.preset
    out_dir = bench.workdir / "videos"
    paths = []
    for seed in episode_seeds("evaluation", p.videos):
        for label, model, overrides in (("frozen", base, {}), ("prefflow", scorer, {"guidance_weight": lam})):
            path = out_dir / f"{task}_seed{seed}_{label}.mp4"
            if not path.exists():
                env = make_env(task, "deploy", p.image_size, p.episode_length)
                try:
                    adapter = LeRobotPolicyAdapter(model.path / "model",
                                                   env_config_for(task, "deploy", p.image_size, p.episode_length))
                    for k, v in overrides.items():
                        setattr(adapter.policy.config, k, v)
                    frames = []
                    run_takeover_episode(env, adapter, seed, GateConfig(max_takeovers=0),
                                         on_frame=lambda o, a, h: frames.append(tile(o["pixels"])))
                    save_video(frames, path)
                finally:
                    env.close()
            paths.append(str(path))
    return paths


def usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


_running_tasks = None  # in a `--jobs` worker: the shared count of tasks being built right now


def _init_worker(running) -> None:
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


def _build_task_in_worker(preset: Preset, workdir: Path, force: tuple[str, ...], task: str, until: str) -> dict:
    """One task's stages in a `--jobs` worker process; the results stay in the stage caches.

    Many stages are small ops that a second thread barely speeds up: on 2 cores, two 300-step scorer trainings at one
    thread each took 38.0 s side by side against 58.3 s one after the other at two threads
    (benchmarks/parallel_scorers.py, docs/benchmarks.md). Base training gains nothing from it and loses nothing
    either (18.7 min for a base beside another task's stages, against 9.3 min alone).
    """
    import multiprocessing

    # A spawned worker inherits "spawn" as its default start method; LeRobot's per-episode video encoding pool
    # would then re-import everything for every episode (3 s of recording became 130 s). Fork, as a plain run does.
    if "fork" in multiprocessing.get_all_start_methods():
        multiprocessing.set_start_method("fork", force=True)
    signal.signal(signal.SIGTERM, _exit_on_signal)  # a stopped worker takes its lerobot-train child with it
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s [{task}] %(name)s: %(message)s", force=True)
    if _running_tasks is not None:
        with _running_tasks.get_lock():
            _running_tasks.value += 1
    try:
        bench = Benchmark(preset, workdir, force=force, before_stage=share_the_cores)
        run_task(bench, task, until, measure_latency_now=False)  # latency is measured later, with the cores free
    finally:
        if _running_tasks is not None:
            with _running_tasks.get_lock():
                _running_tasks.value -= 1
    return bench.stage_seconds


def build_tasks_in_parallel(preset: Preset, workdir: Path, force: tuple[str, ...], until: str, jobs: int) -> dict:
    """Build every task's stages in `jobs` worker processes (a task per worker at a time); returns what they built."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    context = multiprocessing.get_context("spawn")
    running = context.Value("i", 0)
    logger.info("building %d tasks in %d worker processes, the cores shared among the tasks running",
                len(preset.tasks), jobs)
    built: dict[str, dict] = {}
    failures = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_init_worker,
                             initargs=(running,)) as pool:
        futures = {pool.submit(_build_task_in_worker, preset, workdir, force, task, until): task
                   for task in preset.tasks}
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


def _exit_on_signal(signum, frame):
    raise SystemExit(128 + signum)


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
    first = per_task[tasks[0]]
    return {
        "preset": preset.to_dict(), "tasks": tasks, "machine": machine_description(), "methods": methods,
        "chosen_lambda": {t: per_task[t].get("chosen_lambda") for t in tasks},
        "adjusted_lambda": {t: per_task[t].get("adjusted_lambda") for t in tasks},
        "validation_sweeps": {t: per_task[t].get("validation_sweep") for t in tasks},
        "data_curve": {"sizes": sizes, "mean_success": curve}, "grad_norms": grad,
        "latency": first.get("latency", {}), "latency_task": tasks[0],
        "videos": [v for t in tasks for v in per_task[t].get("videos", [])],
        "data": {t: per_task[t].get("data", {}) for t in tasks},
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prefflow-bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick", help="experiment size (default: quick)")
    parser.add_argument("--workdir", type=Path, default=None,
                        help="where every stage caches its output (default: outputs/bench/<preset>)")
    parser.add_argument("--tasks", default=None,
                        help=f"comma-separated tasks instead of the preset's (any of {', '.join(TASKS)})")
    parser.add_argument("--seed", type=int, default=None,
                        help="training seed of the base, scorers and baselines instead of the preset's "
                             "(default workdir: outputs/bench/<preset>_seed<N>, so seeds never share stage folders)")
    parser.add_argument("--stage", choices=STAGES, default="report",
                        help="run the pipeline up to and including this stage (default: everything)")
    parser.add_argument("--jobs", type=int, default=None,
                        help="tasks built at the same time, each in its own process with an equal share of the "
                             "cores (default: as many as there are tasks and cores). The small scorer trains about "
                             "as fast on one thread as on two, so on 2 cores two tasks at a time finish sooner than "
                             "one after the other; --jobs=1 builds them in turn")
    parser.add_argument("--force", default="", help="comma-separated stage names to rebuild even if cached")
    parser.add_argument("--docs", type=Path, default=None,
                        help="where results.md, results.json and figures go (default: docs/paper/ for paper, "
                             "<workdir>/docs otherwise)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", force=True)

    preset = PRESETS[args.preset]
    if args.tasks:
        unknown = set(args.tasks.split(",")) - set(TASKS)
        if unknown:
            parser.error(f"--tasks {sorted(unknown)}: unknown task; choose from {', '.join(TASKS)}")
        preset = Preset(**{**preset.to_dict(), "tasks": tuple(args.tasks.split(","))})
    run_name = preset.name
    if args.seed is not None:
        if args.seed < 0:
            parser.error(f"--seed {args.seed}: a training seed is a non-negative integer")
        preset = Preset(**{**preset.to_dict(), "training_seeds": (args.seed,)})
        run_name = f"{preset.name}_seed{args.seed}"
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs {args.jobs}: give at least 1")
    jobs = min(args.jobs or usable_cores(), len(preset.tasks))
    workdir = args.workdir or Path("outputs") / "bench" / run_name
    force = tuple(s for s in args.force.split(",") if s)
    until = "evaluations" if args.stage == "report" else args.stage
    started = time.time()
    previous_handler = signal.signal(signal.SIGTERM, _exit_on_signal)  # `kill` ends the run via `finally`
    finished = False
    try:
        built_by_workers: dict[str, dict] = {}
        if jobs > 1:
            built_by_workers = build_tasks_in_parallel(preset, workdir, force, until, jobs)
            force = ()  # the workers rebuilt the forced stages; below every stage is read from its cache
        bench = Benchmark(preset, workdir, force=force)
        per_task = {}
        for task in preset.tasks:
            logger.info("=== task %s ===", task)
            per_task[task] = run_task(bench, task, until)
        for path, record in built_by_workers.items():
            bench.stage_seconds[path] = record
        finished = True
    finally:  # an interrupted invocation is recorded too, so that the wall clock of a resumed run adds up
        invocations = record_invocation(workdir, {
            "command": "prefflow-bench " + " ".join(shlex.quote(a) for a in
                                                    (argv if argv is not None else sys.argv[1:])),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(started)), "jobs": jobs,
            "wall_seconds": round(time.time() - started, 1),
            "stages_built": stages_built_since(workdir, preset.tasks, started),
            "finished": finished})
        signal.signal(signal.SIGTERM, previous_handler)
    if args.stage not in ("evaluations", "report"):
        logger.info("stopped after stage %s; outputs in %s", args.stage, workdir)
        return 0
    results = aggregate(preset, per_task)
    results["compute"] = compute_summary(bench.stage_seconds)
    results["compute"]["invocations"] = [i for i in invocations  # the ones that cost time
                                         if i["stages_built"] or not i.get("finished", True)]
    docs = args.docs or (Path("docs") / run_name if preset.name == "paper" else workdir / "docs")
    (docs / "videos").mkdir(parents=True, exist_ok=True)
    copied = []
    for video in results["videos"]:  # small mp4s, kept beside the results so they can be committed
        target = docs / "videos" / Path(video).name
        shutil.copy(video, target)
        copied.append(target.relative_to(docs).as_posix())  # relative to the results folder
    results["videos"] = copied
    command = "prefflow-bench " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    write_report(results, docs / "results.md", docs / "results.json", docs / "figures", command)
    print(f"results: {docs / 'results.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
