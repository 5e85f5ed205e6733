"""Tables, figures and the JSON of every number, in the paper's layout."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path

from ..extras import require_extra
from ..package_data import PACKAGE_ROOT
from .stats import wilson_interval

METHOD_NAMES = {
    "frozen": "Frozen pi05_small", "constant": "Constant correction (control)",
    "shuffled_context": "Shuffled context (control)", "posthoc": "Post-hoc step", "rerank5": "Rerank 5",
    "interv_bc": "Intervention BC", "qgf": "QGF (outcome critic)", "flowdagger": "FlowDAgger",
    "prefflow": "**PreferenceFlow**", "prefflow_offline": "PreferenceFlow, λ from held-out takeovers",
    "prefflow_cross": "PreferenceFlow + cross-state negatives (extension)",
}
TABLE_I_ROWS = ("frozen", "constant", "shuffled_context", "posthoc", "rerank5", "interv_bc", "qgf", "flowdagger",
                "prefflow", "prefflow_offline", "prefflow_cross")


def card_results(results: dict) -> dict:
    """A prefflow-bench results.json as the model card's results table: one row per method and task with its
    successes and 95 % Wilson interval, and a line saying what was run (`prefflow-push --results`)."""
    preset, code = results.get("preset") or {}, results.get("code") or {}
    rows = []
    for method in (*TABLE_I_ROWS, *(m for m in results["methods"] if m not in TABLE_I_ROWS)):
        for task, res in (results["methods"].get(method) or {}).items():
            if not res or "successes" not in res:
                continue
            lo, hi = wilson_interval(res["successes"], res["episodes"])
            rows.append({"method": METHOD_NAMES.get(method, method).strip("*"), "task": task,
                         "successes": f"{res['successes']}/{res['episodes']}",
                         "95 % interval": f"[{100 * lo:.0f}, {100 * hi:.0f}] %"})
    description = (f"Simulated insertion (`prefflow-bench --preset={preset.get('name')}`): "
                   f"{preset.get('flow_steps')} flow steps, split `{preset.get('deploy_split')}`, "
                   f"{preset.get('eval_episodes')} trials per task and method on `{preset.get('eval_seeds')}` seeds, "
                   f"training seeds {preset.get('training_seeds')}"
                   + (f", code {code['git_commit'][:10]}" if code.get("git_commit") else "") + ".")
    return {"description": description, "columns": ["method", "task", "successes", "95 % interval"], "rows": rows}


def is_bench_results(results) -> bool:
    return isinstance(results, dict) and "methods" in results and "tasks" in results and "preset" in results


def cell(result: dict | None) -> str:
    if result is None:
        return "—"
    if result.get("unstable"):
        return "unstable"
    lo, hi = wilson_interval(result["successes"], result["episodes"])
    return f"{100 * result['success_rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def mean_rate(results: list[dict | None]) -> float | None:
    rates = [r["success_rate"] for r in results if r is not None and not r.get("unstable")]
    return 100 * sum(rates) / len(rates) if len(rates) == len(results) and rates else None


def _count(x: int | None) -> str:
    return "—" if x is None else str(x)


def _fmt(x: float | None, signed: bool = False) -> str:
    return "—" if x is None else (f"{x:+.1f}" if signed else f"{x:.1f}")


def table(rows: list[tuple[str, dict]], tasks: list[str], delta_vs: dict | None = None) -> list[str]:
    """rows: (label, {task: result}) → markdown lines with per-task cells, mean and Δ vs the first row."""
    head = "| Method | " + " | ".join(tasks) + " | Mean ↑ |" + (" Δ vs base (pp) |" if delta_vs is not None else "")
    lines = [head, "|" + "---|" * (len(tasks) + 2 + (delta_vs is not None))]
    base_mean = mean_rate([delta_vs.get(t) for t in tasks]) if delta_vs is not None else None
    for label, per_task in rows:
        if not per_task:  # a method this preset does not run
            continue
        m = mean_rate([per_task.get(t) for t in tasks])
        line = f"| {label} | " + " | ".join(cell(per_task.get(t)) for t in tasks) + f" | {_fmt(m)} |"
        if delta_vs is not None:
            delta = None if m is None or base_mean is None or per_task is delta_vs else m - base_mean
            line += f" {_fmt(delta, signed=True)} |"
        lines.append(line)
    return lines


def write_report(results: dict, out_md: Path, out_json: Path, figures_dir: Path, command: str) -> None:
    tasks = results["tasks"]
    r = results["methods"]  # method → task → result
    out_json.parent.mkdir(parents=True, exist_ok=True)
    figures_dir.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(results, indent=2, default=str))
    _plot_data_curve(results, figures_dir / "data_size.png")
    _plot_grad_norms(results, figures_dir / "grad_norm_per_flow_step.png")
    rel = lambda p: Path(p).relative_to(out_md.parent).as_posix() if Path(p).is_relative_to(out_md.parent) else str(p)  # noqa: E731

    md = [f"# Simulated reproduction: preset `{results['preset']['name']}`", "",
          f"Command: `{command}`  ", f"Machine: {results['machine']}  ",
          f"Training seeds: {results['preset']['training_seeds']}; trials per task and method: "
          f"{results['preset']['eval_episodes']} ({results['preset'].get('eval_seeds', 'evaluation')} seeds, "
          "disjoint from data and validation seeds); "
          f"λ chosen on {results['preset']['val_episodes']} validation episodes per task from "
          f"{list(results['preset']['guidance_grid'])}.  ",
          "Cells: success % [95 % Wilson interval]; Mean is the arithmetic mean over tasks.", ""]
    commits = {t: (rec.get("git_commit") or "?")[:10] + (" (dirty)" if rec.get("git_dirty") else "")
               for t, rec in (results.get("task_records") or {}).items()}
    if commits:  # each task's numbers name the code that made them (a task read from its record may be older)
        md += ["Code per task: " + ", ".join(f"{t} `{c}`" + (" (recorded earlier)" if
                                                            results["task_records"][t].get("reused") else "")
                                             for t, c in commits.items()) + "  ", ""]
    if results["preset"]["name"] == "toy":
        md += ["> The toy preset checks that every stage runs; its toy sizes make the numbers meaningless.", ""]
    for t, base in results.get("shipped_bases", {}).items():  # a base that this run did not train
        md += [f"Base ({t}): shipped with the package, sha256 `{base['sha256'][:16]}…`, trained by "
               f"`{base['trained_by']}` (provenance: `lerobot_prefflow/shipped_bases/{t}/provenance.json`).  "]
    md += [""] if results.get("shipped_bases") else []
    md += ["## Table I: main results", ""]
    rows = [m for m in TABLE_I_ROWS if m in r or m in ("frozen", "interv_bc", "qgf", "prefflow")]
    md += table([(METHOD_NAMES[m], r.get(m, {})) for m in rows], tasks, delta_vs=r.get("frozen", {}))
    md += ["", "Chosen λ per task: " + ", ".join(f"{t}: {results['chosen_lambda'].get(t)}" for t in tasks), ""]
    md += _tuning_agreement(results, tasks)
    if _plot_tuning_agreement(results, tasks, figures_dir / "offline_vs_validation.png"):
        md += ["Offline score (share of the held-out human − robot gap closed) against validation success, per λ; "
               "the ringed points are the two picks:", "",
               f"![offline score against validation success]({rel(figures_dir / 'offline_vs_validation.png')})", ""]
    md += _skipped_methods([m for m in ("interv_bc", "qgf") if not r.get(m)])
    md += _ablations(r, tasks, results) + _comparisons(r, tasks, results)
    md += ["## Intervention data quantity", "", f"![success vs takeover episodes]({rel(figures_dir / 'data_size.png')})",
           "", "| takeover episodes | " + " | ".join(map(str, results["data_curve"]["sizes"])) + " |",
           "|---|" + "---|" * len(results["data_curve"]["sizes"]),
           "| mean success % | " + " | ".join(_fmt(x) for x in results["data_curve"]["mean_success"]) + " |", ""]
    if results.get("latency"):  # a preset may measure none (latency_repeats=0)
        md += ["## Chunk latency (same run, same machine)", "", "| mode | median ms | p10–p90 ms |", "|---|---|---|"]
    for mode, lat in results.get("latency", {}).items():
        if isinstance(lat, dict):
            md.append(f"| {mode} | {lat['median_ms']:.1f} | {lat['p10_ms']:.1f}–{lat['p90_ms']:.1f} |")
    if "latency" in results and "guided_over_base" in results["latency"]:
        md.append(f"\nguided / base = {results['latency']['guided_over_base']:.2f}, "
                  f"rerank / base = {results['latency']['rerank_over_base']:.2f}")
    md += ["", "## ‖∇F‖ per flow step during deployment", "",
           f"![grad norms]({rel(figures_dir / 'grad_norm_per_flow_step.png')})", ""]
    if results.get("videos"):
        md += ["## Episode videos (frozen vs guided, same seed)", ""]
        md += [f"- [{Path(v).name}]({v})" for v in results["videos"]]
        md.append("")
    md += ["## Data", "", "| task | demos | takeover episodes | takeover s / episode | pairs | anchors | base success "
           "during takeovers | QGF: failed base rollouts / rollouts |", "|---|---|---|---|---|---|---|---|"]
    for t in tasks:
        d = results["data"].get(t, {})
        md.append(f"| {t} | {d.get('demos')} | {d.get('takeover_episodes')} | {_fmt(d.get('takeover_seconds'))} | "
                  f"{d.get('pairs')} | {d.get('anchors')} | {_fmt(d.get('base_success_with_takeovers'))} | "
                  f"{_count(d.get('qgf_failed_rollouts'))} / {_count(d.get('qgf_rollouts'))} |")
    compute = results.get("compute")
    if compute:
        md += ["", "## Compute", "",
               "Seconds each stage took when it was built, summed over every stage this report used (stages "
               "cached from an earlier run count with their recorded time; latency and videos are not stages).", "",
               "| stage | stages | built in this run | minutes |", "|---|---|---|---|"]
        for kind, row in compute["per_stage"].items():
            md.append(f"| {kind} | {row['stages']} | {row['built_now']} | {row['seconds'] / 60:.1f} |")
        md.append(f"| **total** | | | **{compute['total_seconds'] / 60:.1f}** "
                  f"({compute['total_seconds'] / 3600:.2f} h) |")
        runs = compute.get("invocations") or []
        if runs:
            md += ["", "Wall-clock time of the invocations that built stages, interrupted ones included (with "
                   "`--jobs` above 1 stages overlap, so the wall clock, not the sum above, is the time the run "
                   "took; an interrupted invocation also counts the unfinished stage it lost):", "",
                   "| started (UTC) | jobs | stages built | finished | minutes |", "|---|---|---|---|---|"]
            md += [f"| {r['started']} | {r['jobs']} | {r['stages_built']} | "
                   f"{'yes' if r.get('finished', True) else 'interrupted'} | {r['wall_seconds'] / 60:.1f} |"
                   for r in runs]
            total = sum(r["wall_seconds"] for r in runs)
            md.append(f"| **total** | | | | **{total / 60:.1f}** ({total / 3600:.2f} h) |")
    md += ["", "Every number above is in the JSON: `" + rel(out_json) + "`.", ""]
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(md))


def _tuning_agreement(results: dict, tasks: list[str]) -> list[str]:
    """λ chosen offline on held-out takeovers (prefflow-tune) against λ chosen by validation rollouts."""
    tuning = {t: v for t, v in (results.get("tuning") or {}).items() if v}
    if not tuning:
        return []
    r = results["methods"]
    md = ["### λ without rollouts (prefflow-tune on held-out takeovers)", "",
          "| task | rollout-validation λ | its success | offline λ | its success | offline λ's validation success |",
          "|---|---|---|---|---|---|"]
    for t in tasks:
        v = tuning.get(t)
        if not v:
            continue
        online = cell(r.get("prefflow", {}).get(t))
        offline = online if v["same_as_rollout_pick"] else cell(r.get("prefflow_offline", {}).get(t))
        val = v.get("validation_success_of_offline")
        md.append(f"| {t} | {v['rollout_lambda']} | {online} | {v['offline_lambda']} ({v['offline_schedule']}) | "
                  f"{offline} | {'—' if val is None else f'{100 * val:.0f} %'} |")
    return md + [""]


def code_version(exclude: tuple[str, ...] = ()) -> dict:
    """The repository's commit and whether its package tree had changes (`exclude`: paths under the package that do
    not count); None outside a git checkout. Results name it so a table can be traced to the code that made it."""
    def git(*args: str) -> str | None:
        proc = subprocess.run(["git", "-C", str(PACKAGE_ROOT), *args], capture_output=True, text=True)
        return proc.stdout.strip() if proc.returncode == 0 else None

    dirty = git("status", "--porcelain", "--", ".", *(f":!{path}" for path in exclude))
    return {"git_commit": git("rev-parse", "HEAD"), "git_dirty": None if dirty is None else bool(dirty)}


def machine_description() -> str:
    return f"{platform.platform()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}, no GPU"


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (the `[bench]` extra)."""
    matplotlib = require_extra("matplotlib", "bench", "The benchmark's figures")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_data_curve(results: dict, path: Path) -> None:
    plt = _pyplot()

    curve = results["data_curve"]
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.plot(curve["sizes"], [y if y is not None else float("nan") for y in curve["mean_success"]], "o-")
    ax.set_xlabel("takeover episodes per task")
    ax.set_ylabel("mean success (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.set_title("PreferenceFlow vs intervention data")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_tuning_agreement(results: dict, tasks: list[str], path: Path) -> bool:
    """Per task, each λ's offline score (prefflow-tune's gap closed on held-out takeovers) against its validation
    success, the offline and the rollout pick ringed. False when no task was tuned offline (no figure)."""
    tuning = {t: v for t, v in (results.get("tuning") or {}).items() if v and v.get("offline_scores")}
    if not tuning:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(tuning), figsize=(3.2 * len(tuning), 3.0), squeeze=False)
    for ax, (task, v) in zip(axes[0], ((t, tuning[t]) for t in tasks if t in tuning)):
        sweep = {float(k): rate for k, rate in v["validation_sweep"].items()}
        points = [(c["gap_closed_mean"], 100 * sweep[c["weight"]], c["weight"]) for c in v["offline_scores"]
                  if c["schedule"] == "constant" and c["weight"] in sweep]
        ax.plot([x for x, _, _ in points], [y for _, y, _ in points], "o", color="tab:blue")
        for x, y, lam in points:
            ax.annotate(f"λ={lam:g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
            for pick, colour in ((v["offline_lambda"], "tab:orange"), (v["rollout_lambda"], "tab:green")):
                if lam == pick:
                    ax.plot([x], [y], "o", ms=12, mfc="none", mec=colour)
        ax.set(title=task, xlabel="held-out gap closed (offline)", ylabel="validation success %", ylim=(-5, 105))
    axes[0][0].plot([], [], "o", ms=10, mfc="none", mec="tab:orange", label="offline pick")
    axes[0][0].plot([], [], "o", ms=10, mfc="none", mec="tab:green", label="rollout pick")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _plot_grad_norms(results: dict, path: Path) -> None:
    plt = _pyplot()

    series = results.get("grad_norms", {})
    if series and all(len(norms) == 1 for per_task in series.values() for norms in per_task.values() if norms):
        _plot_single_step_grad_norms(series, path)  # one flow step: a line per method would be a single dot
        return
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    for label, per_task in series.items():
        for task, norms in per_task.items():
            if norms:
                ts = [1 - i / len(norms) for i in range(len(norms))]
                ax.plot(ts, norms, marker=".", label=f"{label} / {task}")
    ax.set_xlabel("flow time t (1 = noise → 0 = action)")
    ax.set_ylabel("mean ‖∇F(s, â0)‖")
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_single_step_grad_norms(series: dict[str, dict[str, list[float]]], path: Path) -> None:
    """Grouped bars of the mean ‖∇F‖ at the deployed sampler's single flow step: methods × tasks."""
    plt = _pyplot()

    methods = list(series)
    tasks = sorted({task for per_task in series.values() for task in per_task})
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    for i, method in enumerate(methods):
        values = [(series[method].get(task) or [float("nan")])[0] for task in tasks]
        ax.bar([j + (i - (len(methods) - 1) / 2) * width for j in range(len(tasks))], values, width, label=method)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("mean ‖∇F(s, â0)‖ (1 flow step)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _skipped_methods(methods: list[str]) -> list[str]:
    if not methods:
        return []
    return ["Not run by this preset: " + ", ".join(METHOD_NAMES[m] for m in methods) + ".", ""]


def _ablations(r: dict, tasks: list[str], results: dict) -> list[str]:
    """Table II, when the preset ran the objective ablations."""
    if not any(k.endswith(("@fixed", "@adjusted")) for k in r):
        return []
    md = ["## Table II: gradient-objective ablation", "",
          "Fixed guidance = the full model's λ; adjusted = the best λ ≤ that on validation episodes.", "",
          "| Training objective | Fixed guidance | Adjusted guidance |", "|---|---|---|"]
    for key, label in (("prefflow", "Full objective"), ("no_cap", "Without gradient-cap loss"),
                       ("no_zero", "Without zero-gradient loss"), ("pref_only", "Preference loss only")):
        fixed = r.get(key if key == "prefflow" else f"{key}@fixed", {})
        adjusted = r.get(key if key == "prefflow" else f"{key}@adjusted", {})
        md.append(f"| {label} | {_fmt(mean_rate([fixed.get(t) for t in tasks]))} | "
                  f"{_fmt(mean_rate([adjusted.get(t) for t in tasks]))} |")
    adjusted_lambda = results.get("adjusted_lambda") or {}
    if any(adjusted_lambda.values()):
        md += ["", "Adjusted λ per task (an adjusted row at the full model's λ reuses the fixed row's trials): "
               + "; ".join(f"{t}: " + ", ".join(f"{v} {lam}" for v, lam in (adjusted_lambda.get(t) or {}).items())
                           for t in tasks)]
    return md + [""]


def _comparisons(r: dict, tasks: list[str], results: dict) -> list[str]:
    """Tables III, IV and the feature-source table, each when the preset ran something to compare."""
    sections = [
        ("Table III: architecture ablation", [("Cross-attention + temporal self-attention", "temporal_sa"),
                                              ("Per-step cross-attention (ours)", "prefflow")]),
        ("Table IV: score-based selection and negative control",
         [("Preference reranking (5 samples)", "rerank5"), ("PreferenceFlow", "prefflow"),
          ("Randomized preference labels", "random_labels"),
          ("Constant correction (mean human − robot, no scorer)", "constant"), ("Shuffled context", "shuffled_context")]),
        ("Frozen features the scorer reads", [("Prefix hidden states (default)", "prefflow"),
                                              ("Prefix input embeddings", "prefix_embeddings")]),
    ]
    md = []
    for title, rows in sections:
        if sum(bool(r.get(key)) for _, key in rows) > 1:
            md += [f"## {title}", ""] + table([(label, r.get(key, {})) for label, key in rows], tasks) + [""]
            if title.startswith("Table IV"):
                md += _constant_note(results)
    return md


def _constant_note(results: dict) -> list[str]:
    constant = {t: c for t, c in (results.get("constant_correction") or {}).items() if c}
    if not constant:
        return []
    return ["Constant correction: the offset (normalised action units) and the scale chosen on validation per task: "
            + "; ".join(f"{t}: {c['offset']} × {c['scale']}" for t, c in constant.items()), ""]
