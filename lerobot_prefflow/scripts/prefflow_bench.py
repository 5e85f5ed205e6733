"""`prefflow-bench`: run the simulated reproduction of the paper end to end (or one stage), resumably.

    prefflow-bench --preset=quick                 # ~10 min: the shipped base against PreferenceFlow on USB
    prefflow-bench --preset=toy                   # minutes: every stage and table at toy sizes
    prefflow-bench --preset=paper                 # the paper's protocol on the four simulated tasks
    prefflow-bench --preset=paper --tasks=usb --stage=base   # one stage alone (its inputs are built if missing)
    prefflow-bench --preset=paper --jobs=1        # one task after the other (default: tasks in parallel, a
                                                  # process each with an equal share of the cores)
    prefflow-bench --preset=metaworld --tasks=assembly-v3   # Meta-World, any v3 task (the [metaworld] extra)

Every stage caches its output under `--workdir` and is skipped when its inputs are unchanged; rerunning after an
interruption resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from pathlib import Path

from ..experiments.bench import STAGES, run_benchmark, summary_lines
from ..experiments.console import Console
from ..experiments.parallel import usable_cores
from ..experiments.presets import PRESETS, Preset, with_overrides
from ..experiments.simulators import checked_tasks
from ..sim.tasks import TASKS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prefflow-bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick", help="experiment size (default: quick)")
    parser.add_argument("--workdir", type=Path, default=None,
                        help="where every stage caches its output (default: outputs/bench/<preset>)")
    parser.add_argument("--tasks", default=None,
                        help=f"comma-separated tasks instead of the preset's (any of {', '.join(TASKS)}; with "
                             "--preset=metaworld, Meta-World v3 tasks such as assembly-v3)")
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
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="change one of the preset's settings (repeatable; JSON values), e.g. --set "
                             "eval_episodes=50 --set guidance_grid=[0.5,1]; the stages it changes are rebuilt")
    parser.add_argument("--verbose", action="store_true",
                        help="every log line on the terminal (default: a line per task and stage kind; the rest in "
                             "<workdir>/bench.log and each stage's stage.log)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", force=True)

    preset = PRESETS[args.preset]
    try:
        preset = with_overrides(preset, args.set)
        # Checked before any work: the task names, and for Meta-World the extra and its MuJoCo pin.
        tasks = checked_tasks(preset, args.tasks.split(",") if args.tasks else preset.tasks)
    except (ValueError, ImportError, RuntimeError) as err:
        parser.error(str(err))
    preset = Preset(**{**preset.to_dict(), "tasks": tasks})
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
    command = "prefflow-bench " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    docs = args.docs or (Path("docs") / run_name if preset.name == "paper" else workdir / "docs")
    console = None if args.verbose else Console(preset.expected_minutes, in_place=None if jobs == 1 else False)
    if console is not None:
        eta = f", about {preset.expected_minutes:g} min on 2 CPU cores" if preset.expected_minutes else ""
        console.print(f"prefflow-bench --preset={preset.name}: {', '.join(preset.tasks)}{eta}; stages cached in "
                      f"{workdir}, logs in {workdir / 'bench.log'} and each stage's stage.log")
    if preset.shipped_base:  # said up front: what this run reuses rather than builds (and a missing one fails now)
        from ..experiments.shipped_base import describe_shipped_base

        try:
            described = [describe_shipped_base(task) for task in preset.tasks]
        except FileNotFoundError as err:
            parser.error(str(err))
        for line in described:
            (console.print if console is not None else print)(line)
    report = run_benchmark(preset, workdir, docs, stage=args.stage, jobs=jobs, force=force, command=command,
                           console=console)
    show = console.print if console is not None else print
    if report is None:
        show(f"stopped after stage {args.stage}; outputs in {workdir}")
        return 0
    results = json.loads(report.with_suffix(".json").read_text())
    show("")
    for line in summary_lines(results):
        show(line)
    show("")
    show(f"report:  {report}")
    show(f"figures: {report.parent / 'figures'}")
    if results.get("videos"):
        show(f"videos:  {report.parent / 'videos'} ({len(results['videos'])} files)")
    show("next:    your own takeovers → pairs → scorer: see README §1–3 (prefflow-pairs, lerobot-train "
         "--policy.type=prefflow)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
