"""The paper's protocol on one task: every method's evaluation, λ chosen on validation seeds, latency and videos.

`run_task` builds (or reads from the stage caches) every stage a task needs, in the order of the paper's tables.
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np

from .controls import run_controls
from .pipeline import SCORER_VARIANTS, Benchmark, episodes_for_data_size


LAMBDA_CAP = 64.0  # the largest λ an extended grid reaches


def choose_lambda(bench: Benchmark, task: str, model, label: str, grid: list[float], extra: dict | None = None):
    """Best validation success over `grid` (ties → the smaller λ, the more conservative choice).

    With `Preset.extend_lambda_grid`, while the best λ is the grid's largest, λ doubles until validation stops
    rising (or `LAMBDA_CAP`), so no method is held back by a grid that ends too early.
    """
    p = bench.preset
    scores = []

    def score(lam: float) -> None:
        res = bench.evaluate(task, model, f"{label}_val", "validation", p.val_episodes,
                             {"guidance.weight": lam, **(extra or {})})
        scores.append((res.info["success_rate"], -lam, lam))

    for lam in grid:
        score(lam)
    while p.extend_lambda_grid and max(scores)[2] == max(s[2] for s in scores) and 2 * max(grid) <= LAMBDA_CAP:
        grid = [*grid, 2 * max(grid)]
        score(grid[-1])
        if scores[-1][0] <= max(scores[:-1])[0]:
            break  # stopped rising
    best = max(scores)
    return best[2], {lam: s for s, _, lam in scores}


def choose_bc(bench: Benchmark, task: str, bcs: dict) -> tuple[tuple, dict]:
    """Intervention BC's (learning rate, steps) with the best validation success (ties → fewer steps, then the
    smaller rate: the smaller change to the base). One untuned fine-tune (`lr` None) is chosen as it is."""
    p = bench.preset
    if list(bcs) == [None]:
        return (None, p.bc_steps), {}
    scores, sweep = [], {}
    for lr, stage in bcs.items():
        for steps in sorted(p.bc_steps_grid):
            res = bench.evaluate(task, stage, f"interv_bc_lr{lr:g}_val", "validation", p.val_episodes,
                                 checkpoint=f"model_{steps}")
            sweep[f"lr={lr:g},steps={steps}"] = res.info["success_rate"]
            scores.append((res.info["success_rate"], -steps, -lr, lr, steps))
    best = max(scores)
    return (best[3], best[4]), sweep


ABLATION_VARIANTS = ("full", "no_cap", "no_zero", "pref_only", "temporal_sa", "random_labels", "prefix_embeddings")
SOURCE_VARIANTS = {"prefix_hidden_states": "full", "prefix_embeddings": "prefix_embeddings",
                   "prefix_both": "prefix_both"}
TUNE_SEED_OFFSET = 80_000  # the held-out takeovers' seeds, within the takeovers range (QGF's rollouts: 50 000)


def tune_offline(bench: Benchmark, task: str, heldout, scorer, seed: int, lam: float, sweep: dict,
                 report) -> dict:
    """λ chosen by prefflow-tune on held-out takeovers against λ chosen by validation rollouts, both deployed."""
    tuned = bench.tune(task, scorer, heldout, "full", seed)
    offline, schedule = tuned.info["guidance"]["weight"], tuned.info["guidance"]["schedule"]
    if offline == lam and schedule == "constant":
        # the same λ as the rollout pick: the same deployment (same scorer, λ, seeds), so its row is reused
        bench_rows = None
    else:
        bench_rows = report("prefflow_offline", tuned)
    # Every candidate's offline score (tuning.json, written by prefflow-tune), for the figure of offline score
    # against validation success.
    tuning = json.loads((tuned.path / "model" / "tuning.json").read_text())
    scores = [{"weight": c["guidance"]["weight"], "schedule": c["schedule_name"],
               "gap_closed_mean": c["gap_closed_mean"], "overshoot_mean": c["overshoot_mean"],
               "anchor_move_mean": c.get("anchor_move_mean"), "feasible": c["feasible"]}
              for c in tuning["candidates"]]
    return {"offline_lambda": offline, "offline_schedule": schedule, "rollout_lambda": lam,
            "validation_success_of_offline": sweep.get(offline), "validation_sweep": sweep,
            "same_as_rollout_pick": bench_rows is None, "heldout_pairs": heldout.info.get("pairs"),
            "offline_scores": scores, "rule": tuning["rule"]["text"]}


def run_task(bench: Benchmark, task: str, until: str, measure_latency_now: bool = True) -> dict:
    p = bench.preset
    seed = p.training_seeds[0]
    out: dict = {"methods": {}, "grad_norms": {}, "data": {}}
    demos = bench.demos(task)
    if until == "demos":
        return out
    trained = bench.base(task, demos)
    if p.shipped_base:
        out["shipped_base"] = {k: trained.info.get(k) for k in ("sha256", "trained_by", "sim_version")}
    base = bench.deployed_base(task, trained)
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
    variants = ABLATION_VARIANTS if p.ablations else ("full",)
    # One feature source named (chosen beforehand, e.g. by another run's offline ranking): it is PreferenceFlow's
    # scorer, and nothing is ranked. With the ablations, "full" stays the default source they are ablations of.
    fixed = SOURCE_VARIANTS[p.feature_sources[0]] if len(p.feature_sources) == 1 and not p.ablations else None
    if fixed:
        variants = (fixed,)
    variants += tuple(SOURCE_VARIANTS[fs] for fs in p.feature_sources if SOURCE_VARIANTS[fs] not in variants)
    scorers = {v: bench.scorer(task, base, pairs, v, seed) for v in variants}
    if fixed:
        scorers["full"] = scorers[fixed]
        out["feature_source"] = p.feature_sources[0]
    heldout = None
    if p.tune_episodes:  # held-out takeovers (their own seeds): pairs no scorer trains on
        tune_takeovers = bench.takeovers(task, base, n_episodes=p.tune_episodes, name="takeovers_tune",
                                         seed_offset=TUNE_SEED_OFFSET)
        # Their anchors come from demos of their own too: the scorer's zero-gradient anchors are its training data.
        tune_demos = bench.demos(task, n_episodes=p.tune_episodes, name="demos_tune", seed_offset=TUNE_SEED_OFFSET)
        heldout = bench.pairs(task, base, tune_takeovers, tune_demos, name="pairs_tune")
    if len(p.feature_sources) > 1:
        if heldout is None:
            raise ValueError("choosing the feature source offline needs held-out takeovers: set tune_episodes")
        ranked = bench.rank_features(task, {SOURCE_VARIANTS[fs]: scorers[SOURCE_VARIANTS[fs]]
                                            for fs in p.feature_sources}, heldout, seed)
        out["feature_ranking"] = ranked.info
        scorers["default_source"], scorers["full"] = scorers["full"], scorers[ranked.info["best"]]
    if p.cross_state_row:  # the extension, on the chosen feature source
        best = out["feature_ranking"]["best"] if "feature_ranking" in out else fixed
        source = SCORER_VARIANTS[best] if best else {}
        scorers["cross_state"] = bench.scorer(task, base, pairs, "cross_state", seed,
                                              overrides={**source, **SCORER_VARIANTS["cross_state"]},
                                              label="cross_state")
    subsets = {}
    for n in p.data_sizes:
        if 0 < n < p.takeover_episodes:
            subsets[n] = bench.scorer(task, base, pairs, "full", seed,
                                      episodes=episodes_for_data_size(pairs.path / "dataset", n), label=f"data{n}")
    if until == "scorers":
        return out
    if p.baselines:
        bcs = {lr: bench.intervention_bc(task, base, takeovers, demos, seed, lr) for lr in p.bc_lrs} \
            or {None: bench.intervention_bc(task, base, takeovers, demos, seed)}
        qgf = bench.qgf(task, base, demos, seed)
        out["data"].update(qgf_rollouts=qgf.info.get("rollout_episodes"),
                           qgf_failed_rollouts=qgf.info.get("failed_rollouts_used"))
    if until == "baselines":
        return out

    # Evaluations: λ chosen on validation seeds, numbers reported on evaluation seeds.
    grid = list(p.guidance_grid)
    n = p.eval_episodes
    m = out["methods"]

    def report(key: str, model, overrides: dict | None = None, label: str | None = None,
               checkpoint: str = "model") -> dict:
        res = bench.evaluate(task, model, label or key, p.eval_seeds, n, overrides, checkpoint)
        result = json.loads((res.path / "result.json").read_text())
        # every episode's (evaluation seed, success): the paired statistics pair methods episode by episode
        m[key] = {**res.info, "outcomes": [[int(s), bool(ok)] for s, ok in zip(result["seeds"], result["successes"],
                                                                                  strict=True)]}
        grad = result.get("grad_norm_per_flow_step")
        if grad:
            out["grad_norms"].setdefault(key, grad)
        return res.info

    report("frozen", base)
    if p.baselines:
        (lr, steps), bc_sweep = choose_bc(bench, task, bcs)
        out["bc_choice"] = {"lr": lr, "steps": steps, "validation": bc_sweep,
                            "mix": {k: bcs[lr].info.get(k) for k in ("segments", "takeover_frames", "demo_episodes",
                                                                      "demo_frames")}}
        report("interv_bc", bcs[lr], checkpoint="model" if lr is None else f"model_{steps}")
        lam_qgf, _ = choose_lambda(bench, task, qgf, "qgf", grid)
        report("qgf", qgf, {"guidance.weight": lam_qgf})
    lam, sweep = choose_lambda(bench, task, scorers["full"], "prefflow", grid)
    out["chosen_lambda"] = lam
    out["validation_sweep"] = sweep
    report("prefflow", scorers["full"], {"guidance.weight": lam})
    if p.tune_episodes:
        out["tuning"] = tune_offline(bench, task, heldout, scorers["full"], seed, lam, sweep, report)
    if p.cross_state_row:
        lam_cross, _ = choose_lambda(bench, task, scorers["cross_state"], "prefflow_cross", grid)
        out["cross_state_lambda"] = lam_cross
        report("prefflow_cross", scorers["cross_state"], {"guidance.weight": lam_cross})
    if p.flowdagger_alphas:
        fd = bench.flowdagger(task, base, pairs, seed)
        scores = []
        for alpha in p.flowdagger_alphas:
            res = bench.evaluate(task, fd, "flowdagger_val", "validation", p.val_episodes, {"steer_weight": alpha})
            scores.append((res.info["success_rate"], -alpha, alpha))
        alpha = max(scores)[2]  # ties → the smaller α, the closer to the frozen base's own noise
        out["flowdagger_alpha"] = {"chosen": alpha, "validation": {a: rate for rate, _, a in scores}}
        report("flowdagger", fd, {"steer_weight": alpha})
    for variant in ("no_cap", "no_zero", "pref_only") if p.ablations else ():
        report(f"{variant}@fixed", scorers[variant], {"guidance.weight": lam}, label=f"{variant}_fixed")
        lam_v, _ = choose_lambda(bench, task, scorers[variant], variant, [g for g in grid if g <= lam])
        out.setdefault("adjusted_lambda", {})[variant] = lam_v
        if lam_v == lam:  # the same scorer, λ and seeds as the fixed row: reuse it rather than rerun it
            m[f"{variant}@adjusted"] = m[f"{variant}@fixed"]
        else:
            report(f"{variant}@adjusted", scorers[variant], {"guidance.weight": lam_v}, label=f"{variant}_adjusted")
    for variant in ("temporal_sa", "random_labels", "prefix_embeddings") if p.ablations else ():
        report(variant, scorers[variant], {"guidance.weight": lam})
    if p.ablations or p.scorer_variants:
        report("rerank5", scorers["full"], {"inference_mode": "rerank", "rerank_candidates": 5})
    if p.scorer_variants:
        lam_post, _ = choose_lambda(bench, task, scorers["full"], "posthoc", grid, {"guidance.schedule": "posthoc"})
        out.setdefault("posthoc_lambda", lam_post)
        report("posthoc", scorers["full"], {"guidance.weight": lam_post, "guidance.schedule": "posthoc"})
    if p.controls:
        run_controls(bench, task, scorers["full"], pairs, lam, report, out)
    curve = {}
    for size in p.data_sizes:
        if size == 0:
            curve[size] = m["frozen"]
        elif size >= p.takeover_episodes:
            curve[size] = m["prefflow"]
        else:
            curve[size] = report(f"data{size}", subsets[size], {"guidance.weight": lam})
    out["data_curve"] = curve
    if measure_latency_now and p.latency_repeats:  # 0: a preset without a latency measurement
        out["latency"] = measure_latency(bench, task, scorers["full"], lam)
    out["videos"] = record_videos(bench, task, base, scorers["full"], lam)
    return out


def measure_latency(bench: Benchmark, task: str, scorer, lam: float) -> dict:
    """Chunk latency of base / guided / rerank modes on one real observation, measured in this run."""
    import torch

    from lerobot.envs import preprocess_observation

    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.sim import make_env

    p = bench.preset
    env_cfg = env_config_for(task, p.deploy_split, p.image_size, p.episode_length)
    env = make_env(task, p.deploy_split, p.image_size, p.episode_length)
    try:
        obs, _ = env.reset(seed=0)
        task_text = env.unwrapped.task_description
    finally:
        env.close()
    timings = {}
    for mode in ("base", "guided", "rerank"):
        adapter = LeRobotPolicyAdapter(scorer.path / "model", env_cfg,
                                       overrides={"inference_mode": mode, "guidance.weight": lam})
        batch = preprocess_observation({"agent_pos": obs["agent_pos"][None],
                                        "pixels": {k: v[None] for k, v in obs["pixels"].items()}})
        batch["task"] = [task_text]
        batch = adapter.preprocessor(adapter.env_preprocessor(batch))
        samples = []
        for i in range(p.latency_repeats + 3):
            start = time.perf_counter()
            with torch.inference_mode():
                adapter.policy.predict_action_chunk(batch)
            if i >= 3:  # warm-up
                samples.append(1000 * (time.perf_counter() - start))
        timings[mode] = {"median_ms": statistics.median(samples), "p10_ms": float(np.percentile(samples, 10)),
                         "p90_ms": float(np.percentile(samples, 90)), "repeats": len(samples)}
    timings["guided_over_base"] = timings["guided"]["median_ms"] / timings["base"]["median_ms"]
    timings["rerank_over_base"] = timings["rerank"]["median_ms"] / timings["base"]["median_ms"]
    return timings


def record_videos(bench: Benchmark, task: str, base, scorer, lam: float) -> list[str]:
    """Frozen and guided rollouts of the same evaluation seed, saved as mp4."""
    from lerobot_prefflow.rollout.episodes import run_takeover_episode
    from lerobot_prefflow.rollout.gate import GateConfig
    from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
    from lerobot_prefflow.rollout.video import save_video, tile
    from lerobot_prefflow.sim import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    p = bench.preset
    out_dir = bench.workdir / "videos"
    paths = []
    for seed in episode_seeds("evaluation", p.videos):
        for label, model, overrides in (("frozen", base, {}), ("prefflow", scorer, {"guidance.weight": lam})):
            split = "" if p.deploy_split == "deploy" else f"_{p.deploy_split}"  # a video per split
            path = out_dir / f"{task}{split}_seed{seed}_{label}.mp4"
            if not path.exists():
                env = make_env(task, p.deploy_split, p.image_size, p.episode_length)
                try:
                    adapter = LeRobotPolicyAdapter(model.path / "model",
                                                   env_config_for(task, p.deploy_split, p.image_size, p.episode_length),
                                                   overrides=overrides)
                    frames = []
                    run_takeover_episode(env, adapter, seed, GateConfig(max_takeovers=0),
                                         on_frame=lambda o, a, h: frames.append(tile(o["pixels"])))
                    save_video(frames, path)
                finally:
                    env.close()
            paths.append(str(path))
    return paths
