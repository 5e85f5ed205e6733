"""Combine `prefflow-bench` runs that differ only in their training seed into one table per paper table.

    python -m lerobot_prefflow.experiments.seeds docs/paper/results.json docs/paper_seed1/results.json \\
        --out docs/paper_seeds.md

Each cell shows every seed's success rate and the pooled rate over all seeds' trials with its 95 % Wilson
interval; the mean columns average the tasks per seed. A JSON of the combined numbers is written beside the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .paired import compare, outcomes_of
from .presets import preset_defaults
from .stats import wilson_interval

# (table, row key, label) in the paper's order; rows a run does not have are left out.
ROWS = [
    ("Table I", "frozen", "Frozen pi05_small"), ("Table I", "constant", "Constant correction (control)"),
    ("Table I", "shuffled_context", "Shuffled context (control)"), ("Table I", "posthoc", "Post-hoc step"),
    ("Table I", "interv_bc", "Intervention BC"), ("Table I", "qgf", "QGF (outcome critic)"),
    ("Table I", "flowdagger", "FlowDAgger"), ("Table I", "prefflow", "**PreferenceFlow**"),
    # an extension of the paper's objective: its own row, beside the paper's, never in its place
    ("Table I", "prefflow_cross", "PreferenceFlow + cross-state negatives (extension)"),
    ("Table II", "no_cap@fixed", "Without gradient cap, fixed λ"),
    ("Table II", "no_cap@adjusted", "Without gradient cap, adjusted λ"),
    ("Table II", "no_zero@fixed", "Without zero-gradient, fixed λ"),
    ("Table II", "no_zero@adjusted", "Without zero-gradient, adjusted λ"),
    ("Table II", "pref_only@fixed", "Preference loss only, fixed λ"),
    ("Table II", "pref_only@adjusted", "Preference loss only, adjusted λ"),
    ("Table III", "temporal_sa", "Cross-attention + temporal self-attention"),
    ("Table IV", "rerank5", "Preference reranking, 5 samples"),
    ("Table IV", "random_labels", "Randomised preference labels"),
    ("Feature source", "prefix_embeddings", "Prefix input embeddings"),
]


def _seed(results: dict) -> int:
    return results["preset"]["training_seeds"][0]


def check_comparable(runs: list[dict]) -> None:
    """Raise unless the runs share every preset setting but the seed and tasks, have distinct seeds and a task."""
    defaults = preset_defaults()  # a setting added after a run was written is that run's default, not a difference

    def protocol(run: dict) -> dict:
        return {k: v for k, v in {**defaults, **run["preset"]}.items() if k not in ("training_seeds", "name", "tasks")}

    first = protocol(runs[0])
    for run in runs[1:]:
        differ = sorted(k for k in set(first) | set(protocol(run)) if first.get(k) != protocol(run).get(k))
        if differ:
            raise ValueError(f"runs differ in {differ}, not only in the training seed; combine runs of one preset "
                             "(prefflow-bench --preset=<p> --seed=<n>)")
    seeds = [_seed(r) for r in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"training seeds {seeds} repeat; give each seed's results.json once")
    if not common_tasks(runs):
        raise ValueError("the runs share no task; combine runs of the same tasks")


def common_tasks(runs: list[dict]) -> list[str]:
    """The tasks every run has, in the first run's order (a run still in progress may report fewer)."""
    return [t for t in runs[0]["tasks"] if all(t in run["tasks"] for run in runs)]


def combine(runs: list[dict], paired: bool = True, sources: list[str] | None = None) -> dict:
    """method → task → {per_seed: [rates %], pooled: {successes, episodes, rate, ci}}, plus per-seed task means,
    and (`paired`) every method against PreferenceFlow episode by episode, which needs per-episode outcomes."""
    check_comparable(runs)
    tasks = common_tasks(runs)
    methods: dict = {}
    for _, key, _ in ROWS:
        if not all(key in run["methods"] for run in runs):
            continue
        per_task = {}
        for task in tasks:
            cells = [run["methods"][key].get(task) for run in runs]
            if any(c is None for c in cells):
                break
            # A method no training seed touches (the frozen shipped base; a control built from seed-independent
            # pairs) replays the same episodes in every seed: pooling those copies would narrow the interval as if
            # they were new trials, so they count once.
            repeated = cells[0].get("outcomes") is not None and all(c.get("outcomes") == cells[0]["outcomes"]
                                                                    for c in cells[1:])
            pooled = cells[:1] if repeated else cells
            successes, episodes = sum(c["successes"] for c in pooled), sum(c["episodes"] for c in pooled)
            lo, hi = wilson_interval(successes, episodes)
            per_task[task] = {"per_seed": [100 * c["success_rate"] for c in cells],
                              "pooled": {"successes": successes, "episodes": episodes,
                                         "rate": 100 * successes / episodes, "ci": [100 * lo, 100 * hi],
                                         "same_episodes_in_every_seed": repeated}}
        else:
            seed_means = [sum(per_task[t]["per_seed"][i] for t in tasks) / len(tasks) for i in range(len(runs))]
            methods[key] = {"tasks": per_task, "mean_per_seed": seed_means,
                            "mean": sum(seed_means) / len(seed_means)}
    left_out = sorted({t for run in runs for t in run["tasks"]} - set(tasks))
    combined = {"seeds": [_seed(r) for r in runs], "tasks": tasks, "tasks_left_out": left_out, "methods": methods,
                "chosen_lambda": {str(_seed(r)): r.get("chosen_lambda") for r in runs},
                "data_curve": data_curve(runs, tasks), "tuning_agreement": tuning_agreement(runs, tasks)}
    if paired:
        combined["paired"] = paired_statistics(runs, list(methods), tasks, sources or [None] * len(runs))
    combined["targets"] = target_checks(combined)
    return combined


def tuning_agreement(runs: list[dict], tasks: list[str]) -> list[dict]:
    """Per seed and task: λ picked offline by prefflow-tune on held-out takeovers against λ picked by validation
    rollouts, with each pick's evaluation success (issue "Tune without a robot"). Empty for runs without tuning."""
    rows = []
    for run in runs:
        for task in tasks:
            v = (run.get("tuning") or {}).get(task)
            if not v:
                continue
            online = run["methods"].get("prefflow", {}).get(task) or {}
            offline = online if v["same_as_rollout_pick"] else run["methods"].get("prefflow_offline", {}).get(task) or {}
            rows.append({"seed": _seed(run), "task": task, "rollout_lambda": v["rollout_lambda"],
                         "rollout_success": online.get("success_rate"), "offline_lambda": v["offline_lambda"],
                         "offline_schedule": v["offline_schedule"], "offline_success": offline.get("success_rate"),
                         "offline_validation_success": v.get("validation_success_of_offline"),
                         "episodes": online.get("episodes")})
    return rows


def tuning_markdown(rows: list[dict]) -> list[str]:
    if not rows:
        return []
    md = ["", "## λ without rollouts: the offline pick against the rollout pick", "",
          "Evaluation success of PreferenceFlow at each pick (the same scorer, the same evaluation seeds); "
          "Δ = offline − rollout, pp.", "",
          "| seed | task | rollout λ | its success % | offline λ | its success % | Δ pp |", "|---|---|---|---|---|---|---|"]
    pct = lambda x: "—" if x is None else f"{100 * x:.0f}"  # noqa: E731
    deltas = []
    for r in rows:
        delta = None if r["offline_success"] is None or r["rollout_success"] is None else \
            100 * (r["offline_success"] - r["rollout_success"])
        deltas += [] if delta is None else [delta]
        md.append(f"| {r['seed']} | {r['task']} | {r['rollout_lambda']} | {pct(r['rollout_success'])} | "
                  f"{r['offline_lambda']} ({r['offline_schedule']}) | {pct(r['offline_success'])} | "
                  f"{'—' if delta is None else f'{delta:+.0f}'} |")
    if deltas:
        same = sum(r["offline_lambda"] == r["rollout_lambda"] for r in rows)
        md += ["", f"Same λ in {same} of {len(rows)}; mean Δ {sum(deltas) / len(deltas):+.1f} pp over "
                   f"{len(deltas)} task × seed cells."]
    return md


# Issue 29's done-when on the mean over tasks and seeds: (method, the comparison, pp against the frozen base).
TARGETS = [("constant", "at most", 10.0), ("shuffled_context", "at most", 10.0), ("prefflow", "at least", 20.0),
           ("interv_bc", "at least", 0.0)]


def target_checks(combined: dict) -> list[dict]:
    """Each of `TARGETS` the runs have: the method's mean minus the frozen base's (pp), whether it meets the target,
    and for PreferenceFlow also its paired interval against the frozen base, which must lie above 0."""
    methods = combined["methods"]
    if "frozen" not in methods:
        return []
    frozen = methods["frozen"]["mean"]
    rows = []
    for key, relation, pp in TARGETS:
        if key not in methods:
            continue
        delta = methods[key]["mean"] - frozen
        met = delta <= pp if relation == "at most" else delta >= pp
        row = {"method": key, "target": f"{relation} frozen {pp:+g} pp", "delta_pp": delta, "met": met}
        vs = ((combined.get("paired") or {}).get("methods", {}).get("frozen") or {}).get("vs_reference")
        if key == "prefflow" and vs:  # frozen − PreferenceFlow, so PreferenceFlow − frozen is its mirror
            lo, hi = -vs["ci_pp"][1], -vs["ci_pp"][0]
            row.update(paired_ci_pp=[lo, hi], met=met and lo > 0)
        rows.append(row)
    return rows


def targets_markdown(rows: list[dict]) -> list[str]:
    if not rows:
        return []
    labels = {key: label for _, key, label in ROWS}
    md = ["", "## Against the targets (issue 29, on the mean over tasks and seeds)", "",
          "| Method | target | measured, pp vs frozen | met |", "|---|---|---|---|"]
    for r in rows:
        measured = f"{r['delta_pp']:+.1f}"
        target = r["target"]
        if "paired_ci_pp" in r:
            measured += f", paired 95 % CI [{r['paired_ci_pp'][0]:+.1f}, {r['paired_ci_pp'][1]:+.1f}]"
            target += ", paired CI above 0"
        md.append(f"| {labels.get(r['method'], r['method'])} | {target} | {measured} | "
                  f"{'yes' if r['met'] else '**no**'} |")
    return md


def paired_statistics(runs: list[dict], methods: list[str], tasks: list[str], sources: list) -> dict:
    """Every method against PreferenceFlow, paired episode by episode (experiments/paired.py)."""
    outcomes = {}
    for key in methods:
        outcomes[key] = {}
        for run, source in zip(runs, sources, strict=True):
            per_task = outcomes_of(run, key, source or f"seed {_seed(run)}'s results")
            outcomes[key][_seed(run)] = {t: per_task[t] for t in tasks}
    if "prefflow" not in outcomes:
        raise ValueError("the runs have no PreferenceFlow row to compare against")
    return compare(outcomes, "prefflow", tasks)


def data_curve(runs: list[dict], tasks: list[str]) -> dict:
    """Mean success over `tasks` per data size and seed (0 episodes: the frozen base; all: PreferenceFlow)."""
    sizes = runs[0]["data_curve"]["sizes"]
    full = runs[0]["preset"]["takeover_episodes"]
    key = lambda n: "frozen" if n == 0 else "prefflow" if n >= full else f"data{n}"  # noqa: E731
    per_seed = []
    for run in runs:
        row = []
        for n in sizes:
            cells = [run["methods"].get(key(n), {}).get(t) for t in tasks]
            missing = any(c is None for c in cells)
            row.append(None if missing else 100 * sum(c["success_rate"] for c in cells) / len(cells))
        per_seed.append(row)
    return {"sizes": sizes, "mean_success_per_seed": per_seed}


def to_markdown(combined: dict, sources: list[str], command: str | None = None) -> str:
    seeds, tasks = combined["seeds"], combined["tasks"]
    slash = " / ".join(f"s{s}" for s in seeds)
    md = [f"# Simulated reproduction over {len(seeds)} training seeds ({', '.join(map(str, seeds))})", "",
          "Each cell: success % per seed (" + slash + "), then the pooled rate over every seed's trials with its "
          "95 % Wilson interval. Mean: the task average per seed, then the average over seeds. †: every seed "
          "replayed the same episodes with the same outcomes (no training seed reaches this method), so they are "
          "pooled once.", "",
          "Sources: " + ", ".join(f"`{s}`" for s in sources), ""]
    if command:
        md += ["Made by:", "", f"    {command}", ""]
    if combined.get("tasks_left_out"):
        md += [f"Tasks not in every run, left out: {', '.join(combined['tasks_left_out'])}.", ""]
    current = None
    for table_name, key, label in ROWS:
        row = combined["methods"].get(key)
        if row is None:
            continue
        if table_name != current:
            current = table_name
            md += ["", f"## {table_name}", "", "| Method | " + " | ".join(tasks) + " | Mean per seed | Mean |",
                   "|" + "---|" * (len(tasks) + 3)]
        cells = []
        for task in tasks:
            c = row["tasks"][task]
            lo, hi = c["pooled"]["ci"]
            cells.append(" / ".join(f"{v:.0f}" for v in c["per_seed"])
                         + f" → {c['pooled']['rate']:.0f} [{lo:.0f}, {hi:.0f}]"
                         + (" †" if c["pooled"].get("same_episodes_in_every_seed") else ""))
        md.append(f"| {label} | " + " | ".join(cells) + " | "
                  + " / ".join(f"{m:.1f}" for m in row["mean_per_seed"]) + f" | {row['mean']:.1f} |")
    md += paired_markdown(combined)
    md += targets_markdown(combined.get("targets") or [])
    curve = combined["data_curve"]
    md += ["", "## Data quantity (mean success %)", "", "| takeover episodes | " + " | ".join(map(str, curve["sizes"]))
           + " |", "|" + "---|" * (len(curve["sizes"]) + 1)]
    for seed, values in zip(seeds, curve["mean_success_per_seed"]):
        md.append(f"| seed {seed} | " + " | ".join("—" if v is None else f"{v:.1f}" for v in values) + " |")
    md += tuning_markdown(combined.get("tuning_agreement") or [])
    md += ["", "## Chosen λ per seed", "", "| seed | " + " | ".join(tasks) + " |", "|" + "---|" * (len(tasks) + 1)]
    for seed, lams in combined["chosen_lambda"].items():
        md.append(f"| {seed} | " + " | ".join(str((lams or {}).get(t)) for t in tasks) + " |")
    return "\n".join(md) + "\n"


def paired_markdown(combined: dict) -> list[str]:
    """The paired comparisons against PreferenceFlow: task-mean success, difference, McNemar per task."""
    stats = combined.get("paired")
    if not stats:
        return []
    tasks = combined["tasks"]
    labels = {key: label for _, key, label in ROWS}
    md = ["", "## Paired against PreferenceFlow", "",
          "Task-mean success with a 95 % bootstrap interval (training seeds resampled, then each task's evaluation "
          "episodes; every seed ran the same episode list, so an episode is drawn once for all seeds); the paired "
          "difference (method − PreferenceFlow, pp) with the same interval; the exact McNemar p-value per task over "
          "every seed's pairs (method-only / PreferenceFlow-only successes in brackets). The seeds share their "
          "episodes, so their pairs are not independent and a pooled McNemar p-value is optimistic; the bootstrap "
          "interval is the one to read.", "",
          "| Method | Mean [95 % CI] | Δ vs PreferenceFlow [95 % CI] | " + " | ".join(f"McNemar {t}" for t in tasks)
          + " |", "|" + "---|" * (len(tasks) + 3)]
    for key, row in stats["methods"].items():
        mean = f"{row['mean']['mean']:.1f} [{row['mean']['ci'][0]:.1f}, {row['mean']['ci'][1]:.1f}]"
        if "vs_reference" in row:
            d = row["vs_reference"]
            delta = f"{d['difference_pp']:+.1f} [{d['ci_pp'][0]:+.1f}, {d['ci_pp'][1]:+.1f}]"
            tests = [f"p={c['p']:.3g} ({c['method_only']}/{c['reference_only']})"
                     for c in (row["mcnemar"][t] for t in tasks)]
        else:
            delta, tests = "—", ["—"] * len(tasks)
        md.append(f"| {labels.get(key, key)} | {mean} | {delta} | " + " | ".join(tests) + " |")
    return md


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lerobot_prefflow.experiments.seeds", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", type=Path, help="results.json of each seed's prefflow-bench run")
    parser.add_argument("--out", type=Path, required=True, help="markdown file to write (a .json goes beside it)")
    parser.add_argument("--no-paired", action="store_true",
                        help="skip the paired statistics (for results files written before per-episode outcomes)")
    args = parser.parse_args(argv)
    if len(args.results) < 2:
        parser.error("give the results.json of at least two seeds")
    missing = [str(p) for p in args.results if not p.is_file()]
    if missing:
        parser.error(f"no such results file: {', '.join(missing)} (prefflow-bench writes <docs>/results.json)")
    runs = [json.loads(p.read_text()) for p in args.results]
    try:
        combined = combine(runs, paired=not args.no_paired, sources=[str(p) for p in args.results])
    except ValueError as err:
        parser.error(str(err))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python -m lerobot_prefflow.experiments.seeds", *map(str, args.results), f"--out {args.out}",
                        *(["--no-paired"] if args.no_paired else [])])
    args.out.write_text(to_markdown(combined, [str(p) for p in args.results], command))
    args.out.with_suffix(".json").write_text(json.dumps(combined, indent=2))
    print(f"combined {len(runs)} seeds: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
