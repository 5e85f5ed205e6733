"""One sweep command: a grid of policy config overrides × seeds → success with 95 % Wilson intervals.

    python -m benchmarks.sweep --grid configs/sweeps/guidance_sweep.json --policy.path=<prefflow checkpoint>
    python benchmarks/sweep.py --grid configs/sweeps/flow_steps.json --policy.path=<...> --flow-steps 1 10

Every cell of the grid (policy × split × detector-bias scale × flow steps × override dict) deploys its frozen
checkpoint as `lerobot-eval` does (`LeRobotPolicyAdapter`, the overrides validated as `--policy.<field>=<value>`)
and runs the same seeds in batched waves (`rollout.evaluation.evaluate_batched`, each episode's flow noise from its
own seed, so rows are paired), the way `prefflow-bench` evaluates (`experiments.pipeline.Benchmark.evaluate`).
Each cell's result is cached under `--out` as a stage (`experiments.stages.run_stage`: `cells/<cell>/result.json`
and `stage.json` with the key of everything it depends on), so an interrupted sweep resumes and a finished cell is
not rerun. `--out` gets `table.md` (markdown, Wilson intervals), `results.json` (every row, per-seed outcomes) and,
when the grid has a `plot` section and matplotlib is installed, `plot.png`.

Seeds come from one purpose's range (`sim.seeds`): `validation` by default. A grid on `evaluation` or `final`
seeds is refused unless `--allow-evaluation-seeds` is given: choose on validation, then evaluate the chosen cells
once (`--purpose evaluation --cells <label> ... --allow-evaluation-seeds`).

Grid JSON (every key optional except what a run needs; the CLI flags of the same name override it):

    {"description": "what this sweep measures",
     "policies": {"scorer": null},            label → path | {"stage": "$task/scorers/full_s0", "checkpoint": "model"}
                                              (a prefflow-bench stage under "workdir"); null: give --policy.path
     "workdir": null,
     "task": "usb", "split": "deploy",        split: one or a list
     "purpose": "validation", "episodes": 20, "seed_offset": 0,
     "episode_length": 300, "image_size": 64, "batch_size": 10,
     "flow_steps": [1, 3],                    num_inference_steps per cell (one or a list); null: the checkpoint's
     "bias_scales": null,                     a list: the split's committed detector bias (every cell's) × each
     "oracle_offset": false,                  add the true detector correction to every action (privileged)
     "params": {"lam": null},                 "$lam" in overrides and stage paths; --set lam=2 (null: required)
     "constant_offset": {"scorer": "<stage>", "pairs": "<stage>"},   defines "$constant_offset" (Table IV's)
     "overrides": [{"guidance.weight": 0}, {"guidance.weight": 1, "guidance.schedule": "ramp"},
                   {"label": "frozen", "policy": "base", "overrides": {}}],
     "plot": {"x": "guidance.weight", "series": "flow_steps", "log_x": false}}

An override dict holds policy config fields as `--policy.<name>` names them (`guidance.weight`,
`guidance.schedule`, `inference_mode`, ...); an unknown field is refused before anything runs, naming the
checkpoint's fields. `$task` and `$split` are always
defined. Rows with the most successes are marked; ties go to the earlier row (list the conservative one first).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import difflib
import fnmatch
import hashlib
import itertools
import json
import re
import string
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: the repository root on the path, for `benchmarks.common`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402

GRID_DEFAULTS = {
    "description": "", "policies": {"policy": None}, "workdir": None, "task": "usb", "split": "deploy",
    "purpose": "validation", "episodes": 20, "seed_offset": 0, "episode_length": 300, "image_size": 64,
    "batch_size": 10, "flow_steps": None, "bias_scales": None, "oracle_offset": False, "params": {},
    "constant_offset": None, "overrides": [{}], "plot": None,
}
GUARDED_PURPOSES = ("evaluation", "final")  # the reported seeds: nothing is tuned on them
CELL_KEYS = {"label", "policy", "overrides"}
DERIVED = "constant_offset"


class GridError(ValueError):
    """A grid (or its flags) that cannot run; the message says what to change."""


# ------------------------------------------------------------------------------------------------- the grid
def load_grid(path: Path) -> dict:
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise GridError(f"--grid {path}: {err}") from err
    unknown = sorted(set(raw) - set(GRID_DEFAULTS))
    if unknown:
        raise GridError(f"--grid {path}: unknown key(s) {unknown}; a grid has {sorted(GRID_DEFAULTS)}")
    grid = {**copy.deepcopy(GRID_DEFAULTS), **raw}
    for key, kind in (("policies", dict), ("params", dict), ("overrides", list)):
        if not isinstance(grid[key], kind):
            raise GridError(f"--grid {path}: \"{key}\" must be a JSON {'object' if kind is dict else 'list'}")
    grid["name"] = Path(path).stem
    return grid


def apply_flags(grid: dict, args) -> dict:
    for key in ("task", "split", "purpose", "episodes", "seed_offset", "episode_length", "batch_size",
                "flow_steps", "bias_scales", "workdir"):
        value = getattr(args, key)
        if value is not None:
            grid[key] = value
    for item in args.set or []:
        name, sep, text = item.partition("=")
        if not sep or not name.isidentifier():
            raise GridError(f"--set {item!r}: use NAME=VALUE (VALUE as JSON, or a plain string)")
        if name not in grid["params"]:
            raise GridError(f"--set {name}: not a parameter of this grid; its parameters: "
                            f"{', '.join(sorted(grid['params'])) or 'none'}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        grid["params"][name] = value
    for item in args.policy_path or []:
        label, sep, path = item.partition("=")
        if sep and label in grid["policies"]:
            grid["policies"][label] = path
        elif len(grid["policies"]) == 1:
            grid["policies"][next(iter(grid["policies"]))] = item
        else:
            raise GridError(f"--policy.path {item!r}: this grid has several policies ({', '.join(grid['policies'])});"
                            " name one: --policy.path=LABEL=PATH")
    return grid


def as_list(value) -> list:
    return list(value) if isinstance(value, list | tuple) else [value]


def substitute(value, params: dict, keep: frozenset = frozenset()):
    """`"$name"` → the parameter's value (any JSON type); `$name` inside a longer string → its text."""
    if isinstance(value, dict):
        return {k: substitute(v, params, keep) for k, v in value.items()}
    if isinstance(value, list):
        return [substitute(v, params, keep) for v in value]
    if not isinstance(value, str) or "$" not in value:
        return value
    whole = re.fullmatch(r"\$\{?(\w+)\}?", value)
    names = [whole.group(1)] if whole else [m[1] or m[2] for m in re.findall(r"\$(?:(\w+)|\{(\w+)\})", value)]
    if any(n in keep for n in names):
        return value
    for name in names:
        if name not in params:
            raise GridError(f"${name} is not a parameter of this grid; its parameters: "
                            f"{', '.join(sorted(params)) or 'none'} (a grid's \"params\" declares them)")
        if params[name] is None:
            raise GridError(f"${name} has no value: pass --set {name}=VALUE")
    if whole:
        return params[whole.group(1)]
    return string.Template(value).substitute({k: str(v) for k, v in params.items()})


def short(value) -> str:
    if isinstance(value, list) and len(value) > 4:
        return "list#" + hashlib.sha256(json.dumps(value).encode()).hexdigest()[:8]
    return value if isinstance(value, str) else json.dumps(value)


def override_label(overrides: dict) -> str:
    return ",".join(f"{k}={short(v)}" for k, v in overrides.items()) or "(checkpoint's config)"


def expand(grid: dict) -> list[dict]:
    """Every cell of the grid, in table order: policy, split, bias scale, flow steps, then the override list."""
    entries = []
    for i, entry in enumerate(grid["overrides"]):
        if not isinstance(entry, dict):
            raise GridError(f"overrides[{i}]: an override dict or {{\"label\", \"policy\", \"overrides\"}}, "
                            f"got {entry!r}")
        wrapped = "overrides" in entry and set(entry) <= CELL_KEYS
        overrides = entry["overrides"] if wrapped else entry
        policy = entry.get("policy") if wrapped else None
        if policy is not None and policy not in grid["policies"]:
            raise GridError(f"overrides[{i}]: policy {policy!r} is not one of the grid's "
                            f"({', '.join(grid['policies'])})")
        entries.append((i, entry.get("label") if wrapped else None, policy, overrides))
    cells = []
    for policy, split, bias, steps, (i, label, only, overrides) in itertools.product(
            grid["policies"], as_list(grid["split"]), as_list(grid["bias_scales"]), as_list(grid["flow_steps"]),
            entries):
        if only is not None and only != policy:
            continue
        params = {**grid["params"], "task": grid["task"], "split": split}
        resolved = substitute(overrides, params, keep=frozenset({DERIVED}))
        if steps is not None:
            resolved.setdefault("num_inference_steps", steps)
        shown = {k: v for k, v in resolved.items() if not (k == "num_inference_steps" and steps is not None)}
        cells.append({"index": len(cells), "entry": i, "policy": policy, "split": split, "bias_scale": bias,
                      "flow_steps": resolved.get("num_inference_steps"), "overrides": resolved,
                      "label": label or override_label(shown)})
    if not cells:
        raise GridError("the grid has no cells (every override entry names a policy the grid does not run)")
    return cells


def select(cells: list[dict], patterns: list[str] | None) -> list[dict]:
    if not patterns:
        return cells
    chosen = [c for c in cells if any(p == str(c["index"]) or fnmatch.fnmatchcase(c["label"], p) for p in patterns)]
    if not chosen:
        raise GridError(f"--cells {' '.join(patterns)} matches no cell; the cells: "
                        + "; ".join(f"{c['index']}: {c['label']}" for c in cells))
    return chosen


def policy_paths(grid: dict, used: set[str]) -> dict[str, Path]:
    paths = {}
    for label in used:
        ref = grid["policies"][label]
        params = {**grid["params"], "task": grid["task"], "split": as_list(grid["split"])[0]}
        if ref is None:
            raise GridError(f"policy {label!r} has no path: pass --policy.path=<checkpoint>"
                            + ("" if len(grid["policies"]) == 1 else f" (here --policy.path={label}=<checkpoint>)"))
        if isinstance(ref, dict):
            if not grid["workdir"]:
                raise GridError(f"policy {label!r} is a prefflow-bench stage ({ref}): pass --workdir")
            path = Path(grid["workdir"]) / substitute(ref["stage"], params) / ref.get("checkpoint", "model")
        else:
            path = Path(substitute(ref, params))
        if not (path / "config.json").is_file():
            raise GridError(f"policy {label!r}: {path} is not a checkpoint folder (no config.json)")
        paths[label] = path
    return paths


def check_overrides(cells: list[dict], paths: dict[str, Path]) -> None:
    """Every override names a field of its checkpoint's config (config.json lists them all; `guidance.<name>` for
    prefflow's nested guidance, an older checkpoint's flat fields read as nested) or one of Table IV's controls
    (`experiments.controls.CONTROL_KEYS`, which wrap the policy)."""
    from lerobot_prefflow.experiments.controls import CONTROL_KEYS
    from lerobot_prefflow.guidance_config import nest_flat_fields, renamed_flags_error

    for cell in cells:
        config, _ = nest_flat_fields(json.loads((paths[cell["policy"]] / "config.json").read_text()))
        nested = {f"guidance.{k}" for k in config.get("guidance") or {}}
        fields = sorted((set(config) - {"type", "guidance"}) | nested)
        for name in cell["overrides"]:
            if (renamed := renamed_flags_error([f"--{name}"], prefix="--")) is not None:
                raise GridError(f"cell {cell['index']} ({cell['label']}): {renamed}")
            if name not in fields and name not in CONTROL_KEYS:  # Table IV's controls wrap the policy instead
                near = difflib.get_close_matches(name, fields, n=3)
                raise GridError(
                    f"cell {cell['index']} ({cell['label']}): {name!r} is not a field of policy {cell['policy']!r} "
                    f"(type {config.get('type')}, {paths[cell['policy']]})"
                    + (f"; did you mean {', '.join(near)}?" if near else "")
                    + f"\nvalid fields: {', '.join(fields)}")


def check_purpose(grid: dict, allow: bool) -> None:
    if grid["purpose"] in GUARDED_PURPOSES and not allow:
        raise GridError(f"this sweep asks for {grid['purpose']!r} seeds, the reported ones: nothing is tuned on "
                        "them. Sweep on validation seeds; to evaluate the chosen cells once, add "
                        "--allow-evaluation-seeds")


# ------------------------------------------------------------------------------------------------- running
def fingerprint(path: Path) -> dict:
    """What a cached cell depends on in its checkpoint: JSON files by content, weights by size and mtime."""
    files = {}
    for f in sorted(path.iterdir()):
        if f.is_file():
            files[f.name] = (hashlib.sha256(f.read_bytes()).hexdigest()[:16] if f.suffix == ".json"
                             else [f.stat().st_size, f.stat().st_mtime_ns])
    return {"path": str(path.resolve()), "files": files}


def scaled_split(split, scale: float):
    """`split` with its shared detector bias and every cell's multiplied by `scale`."""
    cells = tuple(dataclasses.replace(c, bias=tuple(scale * b for b in c.bias)) for c in split.cells)
    shared = tuple(scale * b for b in split.port_estimate_bias)
    return dataclasses.replace(split, cells=cells, port_estimate_bias=shared)


def make_env(grid: dict, split: str, bias_scale, oracle_offset: bool):
    """The sim env, wrapped to record each episode's cell and final errors (privileged, read after the fact),
    with the split's detector bias scaled and, for `oracle_offset`, the true correction added to every action."""
    import gymnasium as gym
    import numpy as np

    from lerobot_prefflow.sim import make_env as make_sim_env
    from lerobot_prefflow.sim.tasks import get_split

    class SweepEnv(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.episodes: dict[int, dict] = {}
            self.seed_now, self.correction = None, None

        def reset(self, *, seed=None, options=None):
            obs, info = self.env.reset(seed=seed, options=options)
            sim = self.env.unwrapped
            self.seed_now = seed
            self.correction = sim.true_port_in_frame() if oracle_offset else None
            self.episodes[seed] = {"cell": sim.cell}
            return obs, info

        def step(self, action):
            if self.correction is not None:
                action = action + self.correction.astype(np.asarray(action).dtype)
            obs, reward, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                err = self.env.unwrapped.port_errors()
                self.episodes[self.seed_now].update(
                    {k: err[k] for k in ("lateral_err", "yaw_err", "insertion_depth", "misalignment")})
            return obs, reward, terminated, truncated, info

    env = SweepEnv(make_sim_env(grid["task"], split, grid["image_size"], grid["episode_length"]))
    if bias_scale is not None:
        env.unwrapped.split_spec = scaled_split(get_split(split), bias_scale)
    return env


def mm_deg(bias) -> list[float]:
    import math

    return [round(1e3 * float(bias[0]), 3), round(1e3 * float(bias[1]), 3), round(math.degrees(float(bias[2])), 3)]


def run_cells(grid: dict, cells: list[dict], paths: dict[str, Path], out: Path) -> list[dict]:
    common.register_plugin()
    from lerobot_prefflow.experiments.controls import split_controls
    from lerobot_prefflow.experiments.pipeline import deploy_fingerprint, mean_grad_norm_per_flow_step
    from lerobot_prefflow.experiments.stages import StageResult, run_stage
    from lerobot_prefflow.experiments.stats import wilson_interval
    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.rollout.evaluation import evaluate_batched
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim.seeds import episode_seeds
    from lerobot_prefflow.sim.tasks import get_split

    task = grid["task"]
    try:
        seeds = episode_seeds(grid["purpose"], grid["episodes"], grid["seed_offset"])
    except ValueError as err:
        raise GridError(str(err)) from err
    batch = max(1, min(grid["batch_size"], len(seeds)))
    derived = {}
    if any(f"${DERIVED}" in json.dumps(c["overrides"]) for c in cells):
        from lerobot_prefflow.experiments.controls import constant_offset

        spec = grid[DERIVED]
        if not spec:
            raise GridError(f"${DERIVED} is used but the grid has no \"{DERIVED}\" section (its scorer and pairs)")
        params = {**grid["params"], "task": task, "split": as_list(grid["split"])[0]}
        stage = {k: Path(grid["workdir"] or ".") / substitute(spec[k], params)
                 for k in ("scorer", "pairs")}
        derived[DERIVED] = constant_offset(StageResult("scorer", stage["scorer"], "", True, {}),
                                           StageResult("pairs", stage["pairs"], "", True, {}))
    envs: dict[tuple, list] = {}
    rows = []
    try:
        for n, cell in enumerate(cells, 1):
            overrides = substitute(cell["overrides"], derived)
            key = (cell["split"], cell["bias_scale"])
            inputs = {"policy": fingerprint(paths[cell["policy"]]), "task": task, "split": cell["split"],
                      "deploy": deploy_fingerprint(task, cell["split"]), "purpose": grid["purpose"],
                      "seeds": [seeds[0], len(seeds)], "overrides": overrides,
                      "episode_length": grid["episode_length"], "image_size": grid["image_size"],
                      "batch_size": batch, "bias_scale": cell["bias_scale"], "oracle_offset": grid["oracle_offset"]}

            def build(tmp: Path, cell=cell, overrides=overrides, key=key) -> dict:
                if key not in envs:  # one pool of envs at a time (cells come ordered by split and bias)
                    close(envs)
                    envs[key] = [make_env(grid, cell["split"], cell["bias_scale"], grid["oracle_offset"])
                                 for _ in range(batch)]
                for env in envs[key]:
                    env.episodes = {}
                config_overrides, wrap = split_controls(overrides)
                adapter = LeRobotPolicyAdapter(paths[cell["policy"]],
                                               env_config_for(task, cell["split"], grid["image_size"],
                                                              grid["episode_length"]), overrides=config_overrides,
                                               wrap=wrap)
                guided = adapter.policy.record_guidance_stats() if isinstance(adapter.policy.config, PrefflowConfig) else []
                start = time.time()
                result = evaluate_batched(adapter, task, seeds, envs[key])
                result["wall_s"] = round(time.time() - start, 1)
                result["grad_norm_per_flow_step"] = mean_grad_norm_per_flow_step(guided)
                episodes = {s: e for env in envs[key] for s, e in env.episodes.items()}
                result["per_episode"] = [episodes.get(s, {}) for s in result["seeds"]]
                result["overrides"] = overrides
                (tmp / "result.json").write_text(json.dumps(result, indent=2, default=str))
                return {"successes": int(sum(result["successes"])), "episodes": len(seeds)}

            stage = run_stage(f"sweep:{grid['name']}:{cell['index']}", out / "cells" / cell_dir(cell), inputs, build)
            result = json.loads((stage.path / "result.json").read_text())
            ok = [bool(s) for s in result["successes"]]
            split = get_split(cell["split"])
            bias = split if cell["bias_scale"] is None else scaled_split(split, cell["bias_scale"])
            row = {"index": cell["index"], "label": cell["label"], "policy": cell["policy"],
                   "policy_path": str(paths[cell["policy"]]), "split": cell["split"],
                   "flow_steps": cell["flow_steps"], "bias_scale": cell["bias_scale"],
                   "overrides": cell["overrides"], "successes": sum(ok), "episodes": len(ok),
                   "success_rate": sum(ok) / len(ok), "wilson95": list(wilson_interval(sum(ok), len(ok))),
                   "seeds": result["seeds"], "per_seed": ok, "wall_s": result.get("wall_s"),
                   "grad_norm_per_flow_step": result.get("grad_norm_per_flow_step"),
                   "cached": stage.skipped, "dir": str(stage.path)}
            if split.cells:
                cells_of = [e.get("cell") for e in result["per_episode"]]
                row["per_cell"] = {c: [sum(o for o, e in zip(ok, cells_of, strict=True) if e == c),
                                       cells_of.count(c)] for c in split.cell_names}
                row["cell_bias_mm_deg"] = {c: mm_deg(bias.bias_for(task, c)) for c in split.cell_names}
            else:
                row["bias_mm_deg"] = mm_deg(bias.bias_for(task))
            mis = sorted(e["misalignment"] for e in result["per_episode"] if "misalignment" in e)
            row["median_final_misalignment_mm"] = round(1e3 * mis[len(mis) // 2], 3) if mis else None
            rows.append(row)
            print(f"[{n}/{len(cells)}] {cell['policy']} {cell['split']} T={cell['flow_steps']} {cell['label']}: "
                  f"{row['successes']}/{row['episodes']}{' (cached)' if stage.skipped else ''}", flush=True)
    finally:
        close(envs)
    return rows


def close(envs: dict) -> None:
    for pool in envs.values():
        for env in pool:
            env.close()
    envs.clear()


def cell_dir(cell: dict) -> str:
    """A cell's folder: readable, and named by what the cell is (not its place in the list), so that a grid
    extended with more entries reuses the cells it already ran."""
    parts = [cell["policy"], cell["split"], f"T{cell['flow_steps']}" if cell["flow_steps"] is not None else "",
             f"bias{cell['bias_scale']:g}" if cell["bias_scale"] is not None else "",
             cell["label"] if cell["overrides"] else "default"]
    name = re.sub(r"[^A-Za-z0-9.=,_-]+", "_", "_".join(p for p in parts if p))[:90]
    what = json.dumps([cell[k] for k in ("policy", "split", "bias_scale", "overrides")], sort_keys=True)
    return f"{name}_{hashlib.sha256(what.encode()).hexdigest()[:8]}"


# ------------------------------------------------------------------------------------------------- outputs
def table(grid: dict, rows: list[dict]) -> str:
    varies = {k: len({json.dumps(r[k]) for r in rows}) > 1 for k in ("policy", "split")}
    biased = any(r["bias_scale"] is not None for r in rows)
    cell_names = list(dict.fromkeys(c for r in rows for c in r.get("per_cell", {})))
    rates = [r["successes"] / r["episodes"] for r in rows]
    best = max(rates)
    bold = len(set(rates)) > 1  # the best rows in bold, when rows differ
    seeds = rows[0]["seeds"]
    head = (f"{grid['name']}: {grid['task']}, {grid['purpose']} seeds {seeds[0]}–{seeds[-1]} "
            f"({len(seeds)} per row, the same seeds and flow noise in every row)")
    cols = ([("policy", lambda r: r["policy"])] if varies["policy"] else []) \
        + ([("split", lambda r: r["split"])] if varies["split"] else []) \
        + [("flow steps", lambda r: r["flow_steps"] if r["flow_steps"] is not None else "checkpoint's")] \
        + ([("bias ×", lambda r: f"{r['bias_scale']:g}" if r["bias_scale"] is not None else "1"),
            ("bias (x mm, y mm, yaw °)", lambda r: "(" + ", ".join(f"{v:+.2f}" for v in r["bias_mm_deg"]) + ")"
             if "bias_mm_deg" in r else "per cell")] if biased else []) \
        + [("overrides", lambda r: r["label"]),
           (f"success ({grid['task']}, {'/'.join(dict.fromkeys(r['split'] for r in rows))})",
            lambda r: ("**{}/{}**" if bold and r["successes"] / r["episodes"] == best else "{}/{}").format(
                r["successes"], r["episodes"])),
           ("95 % Wilson", lambda r: f"[{100 * r['wilson95'][0]:.0f}, {100 * r['wilson95'][1]:.0f}] %")] \
        + [(c, lambda r, c=c: "{}/{}".format(*r["per_cell"][c]) if c in r.get("per_cell", {}) else "")
           for c in cell_names] \
        + [("median final misalignment mm", lambda r: f"{r['median_final_misalignment_mm']:.2f}"
            if r["median_final_misalignment_mm"] is not None else "")]
    lines = [head, "", "| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(f(r)) for _, f in cols) + " |" for r in rows]
    top = next(r for r in rows if r["successes"] / r["episodes"] == best)
    lines += ["", f"best: row {top['index']} ({top['policy']}, {top['split']}, T={top['flow_steps']}, {top['label']})"
              f" {top['successes']}/{top['episodes']}; ties → the earlier row"]
    return "\n".join(lines) + "\n"


def field(row: dict, name: str):
    return row[name] if name in ("flow_steps", "split", "bias_scale", "policy", "label") else row["overrides"].get(name)


def plot(grid: dict, rows: list[dict], path: Path) -> bool:
    """Success against `plot.x`, a line per `plot.series` value, with Wilson intervals; False without matplotlib."""
    try:
        import matplotlib
    except ImportError:
        print("plot skipped: matplotlib is not installed (pip install 'lerobot_policy_prefflow[bench]')")
        return False
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = grid["plot"]
    x_name, series = spec["x"], spec.get("series")
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    numeric = all(isinstance(field(r, x_name), int | float) for r in rows)
    categories = list(dict.fromkeys(str(field(r, x_name)) for r in rows))
    groups = {}
    for r in rows:
        groups.setdefault(field(r, series) if series else None, []).append(r)
    for value, pts in groups.items():
        name = f"{series}={value}" if series and value is not None else (series and "other") or "success"
        line = [r for r in pts if not (spec.get("log_x") and numeric and (field(r, x_name) or 0) <= 0)]
        for r in pts:
            if r not in line:  # x ≤ 0 on a log axis (λ = 0: the frozen base) as a horizontal line
                ax.axhline(100 * r["success_rate"], ls="--", lw=1, color="k", label=f"{r['label']}")
        if not line:
            continue
        xs = [field(r, x_name) if numeric else categories.index(str(field(r, x_name))) for r in line]
        order = sorted(range(len(xs)), key=lambda i: xs[i])
        ys = [100 * line[i]["success_rate"] for i in order]
        err = [[ys[j] - 100 * line[i]["wilson95"][0] for j, i in enumerate(order)],
               [100 * line[i]["wilson95"][1] - ys[j] for j, i in enumerate(order)]]
        ax.errorbar([xs[i] for i in order], ys, yerr=err, marker="o", capsize=3, label=name)
    if spec.get("log_x") and numeric:
        ax.set_xscale("log", base=2)
    if not numeric:
        ax.set_xticks(range(len(categories)), categories, rotation=30, ha="right", fontsize=7)
    ax.set_xlabel(x_name)
    ax.set_ylabel(f"{grid['purpose']} success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{grid['name']}: {grid['task']}, {rows[0]['episodes']} episodes per point", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def write_outputs(grid: dict, rows: list[dict], out: Path, argv: list[str], draw: bool) -> None:
    from lerobot_prefflow.atomic import write_text

    text = table(grid, rows)
    write_text(out / "table.md", text)
    public = {k: v for k, v in grid.items() if k != "name"}
    write_text(out / "results.json", json.dumps({"grid": grid["name"], "command": ["benchmarks.sweep", *argv],
                                                 "settings": public, "rows": rows}, indent=2, default=str))
    print("\n" + text)
    drawn = draw and grid["plot"] and plot(grid, rows, out / "plot.png")
    print(f"wrote {out / 'table.md'}, {out / 'results.json'}" + (f", {out / 'plot.png'}" if drawn else ""))


# ------------------------------------------------------------------------------------------------- CLI
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", required=True, type=Path, help="a grid JSON, e.g. configs/sweeps/guidance_sweep.json")
    p.add_argument("--policy.path", dest="policy_path", action="append",
                   help="PATH, or LABEL=PATH for a grid with several policies (repeatable)")
    p.add_argument("--workdir", default=None, help="the prefflow-bench workdir of the grid's stage policies")
    p.add_argument("--task", default=None)
    p.add_argument("--split", nargs="+", default=None)
    p.add_argument("--purpose", default=None, help="seed range (sim.seeds): validation (default), evaluation, ...")
    p.add_argument("--allow-evaluation-seeds", action="store_true",
                   help="run on evaluation / final seeds (only to evaluate cells chosen on validation)")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--seed-offset", type=int, default=None, help="first seed's offset in the purpose's range")
    p.add_argument("--flow-steps", type=int, nargs="+", default=None, help="num_inference_steps per cell")
    p.add_argument("--bias-scales", type=float, nargs="+", default=None,
                   help="multiples of the split's committed detector bias, one row each (calibration)")
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="episodes stepped together")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="a grid parameter ($NAME)")
    p.add_argument("--cells", nargs="+", default=None, metavar="CELL",
                   help="run only these cells: indices or override labels (shell patterns); see --list")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: outputs/sweeps/<grid>_<task>_<purpose>)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--list", action="store_true", help="print the cells and exit")
    return p


def main(argv: list[str] | None = None) -> list[dict]:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = parser()
    args = p.parse_args(argv)
    try:
        grid = apply_flags(load_grid(args.grid), args)
        check_purpose(grid, args.allow_evaluation_seeds)
        cells = select(expand(grid), args.cells)
        if args.list:
            for c in cells:
                print(f"{c['index']}: {c['policy']} {c['split']} bias×{c['bias_scale']} T={c['flow_steps']} "
                      f"{c['label']}")
            return []
        paths = policy_paths(grid, {c["policy"] for c in cells})
        check_overrides(cells, paths)
        out = args.out or Path("outputs/sweeps") / f"{grid['name']}_{grid['task']}_{grid['purpose']}"
        rows = run_cells(grid, cells, paths, out)
    except GridError as err:
        p.error(str(err))
    write_outputs(grid, rows, out, argv, draw=not args.no_plot)
    return rows


if __name__ == "__main__":
    main()
