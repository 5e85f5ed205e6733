"""`prefflow-bench`: the paper's experiments, reproduced on the simulated insertion tasks.

Stages per task, each cached on disk and resumable (see `stages.py`):

    demos → base (pi05_small, lerobot-train) → takeovers (frozen base + scripted human) → pairs (prefflow-pairs)
          → scorers (lerobot-train --policy.type=prefflow, one per variant) → baselines (Intervention BC, QGF)
          → evaluations (validation sweep of λ, then the reported trials) → report (docs/results.md + JSON + plots)
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from lerobot_prefflow.package_data import config_file
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
from lerobot_prefflow.sim import SIM_VERSION

from .console import Console, output_to
from .presets import Preset
from .runner import BIN, SCORER_THREADS, lerobot_train, run_script  # noqa: F401  (SCORER_THREADS re-exported)
from .stage_files import (  # noqa: F401  (re-exported: the benchmark's scripts and tests import them from here)
    _last_metrics,
    _pairs_counts,
    deploy_fingerprint,
    episodes_for_data_size,
    mean_grad_norm_per_flow_step,
    pair_episode_table,
    typed_config,
    write_deployed_checkpoint,
)
from .stages import StageResult, run_stage

logger = logging.getLogger(__name__)
BASE_CONFIG = config_file("sim/base_pi05_small.json")
SCORER_CONFIG = config_file("sim/scorer_prefflow.json")
# QGF's failed base rollouts come from the takeovers seed range, above the takeover episodes' own seeds; at most
# this many times the failures wanted are rolled out (a base that almost never fails gives its critic fewer).
QGF_ROLLOUT_SEED_OFFSET = 50_000
QGF_ROLLOUT_CAP_FACTOR = 10


def _file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]

# Scorer variants: (name, lerobot-train --policy.* overrides; `label_flips.LABEL_FLIP_KEYS` instead transform the
# pairs dataset). "full" is PreferenceFlow.
SCORER_VARIANTS: dict[str, dict] = {
    "full": {},
    "no_cap": {"lambda_cap": 0.0},
    "no_zero": {"lambda_zero": 0.0},
    "pref_only": {"lambda_cap": 0.0, "lambda_zero": 0.0},
    "temporal_sa": {"temporal_self_attention": True},
    "random_labels": {"label_flip_fraction": 0.5},  # a dataset transform (label_flips.py), not a policy flag
    "prefix_embeddings": {"feature_source": "prefix_embeddings"},
    "prefix_both": {"feature_source": "prefix_both"},
    # an extension of the paper's objective: another takeover episode's human chunk as a negative at each state
    "cross_state": {"lambda_cross_state": 1.0},
}
# Variant keys that select a policy type instead of setting a flag; the key keeps its old name, so the stage key
# (and a cached scorer) is unchanged (policies/prefflow_temporal).
VARIANT_TYPES = {"temporal_self_attention": "prefflow_temporal"}


class Benchmark:
    """Runs one preset in `workdir`; every stage can also be run alone through `run_stages`."""

    base_config = BASE_CONFIG  # the base's lerobot-train config (another simulator's subclass has its own)

    def base_train_args(self) -> list[str]:
        """`lerobot-train` flags for the base beyond its config file, from the preset: its `base_overrides` (none in
        the insertion sim's presets, whose config holds everything; a simulator whose preset sets what the base
        sees adds to this)."""
        return [f"--{o}" for o in self.preset.base_overrides]
    supported_controls = ("constant", "shuffled_context")  # Table IV's controls `Preset.controls` runs here

    def __init__(self, preset: Preset, workdir: Path, force: tuple[str, ...] = (),
                 before_stage: Callable[[], object] | None = None, console: Console | None = None):
        self.preset = preset
        self.console = console  # set: each stage's output goes to its `stage.log`, a line per kind to the terminal
        self.workdir = Path(workdir).resolve()  # subprocesses run in other folders
        self.force = set(force)
        self.before_stage = before_stage  # e.g. a `--jobs` worker re-sharing the cores
        # Every stage this run used, with the seconds it took when it was built (now or in an earlier run).
        self.stage_seconds: dict[str, dict] = {}

    def _stage(self, name: str, path: Path, inputs: dict, build) -> StageResult:
        if self.before_stage is not None:
            self.before_stage()
        kind = re.sub(r"_w\d+$", "", name.split(":")[0])  # a later wave of rollouts is still rollouts
        if self.console is not None:
            build = _logged(build)
        result = run_stage(name, path, inputs, build, force=kind in self.force)
        if self.console is not None:
            self.console.stage(name, result.info.get("seconds") or 0.0, result.skipped)
        self.stage_seconds[str(result.path)] = {"stage": kind, "seconds": result.info.get("seconds"),
                                                "cached": result.skipped}
        return result

    @property
    def scored_steps(self) -> int:
        """K as the scorers train (the scorer config's `scored_steps`): the pairs' and the QGF critic's window."""
        return json.loads(SCORER_CONFIG.read_text())["policy"]["scored_steps"]

    def _task_dir(self, task: str, deployed: bool = True) -> Path:
        """`workdir/task`, or below it a folder per non-default split the stage depends on (demos, base: the demo
        split; the rest: both), so a preset on other splits never rebuilds over the default splits' stages."""
        p = self.preset
        splits = ((p.demo_split, "demo"), (p.deploy_split, "deploy")) if deployed else ((p.demo_split, "demo"),)
        return self.workdir.joinpath(task, *(split for split, default in splits if split != default))

    # 1. ---------------------------------------------------------------------------------------------------
    def demos(self, task: str, n_episodes: int | None = None, name: str = "demos", seed_offset: int = 0) -> StageResult:
        """Expert demos of `task`; `name` / `seed_offset` for another set (e.g. the held-out pairs' anchors)."""
        from lerobot_prefflow.rollout.recording import record_demos

        p, n = self.preset, n_episodes or self.preset.demos
        inputs = {"task": task, "demos": n, "image_size": p.image_size, "episode_length": p.episode_length,
                  "sim_version": SIM_VERSION}
        # Only settings off their defaults join the key, so a `demo` run's demos (and bases) keep their cached key.
        inputs |= {k: v for k, v in (("split", p.demo_split), ("seed_offset", seed_offset)) if v not in ("demo", 0)}

        def build(tmp: Path) -> dict:
            summary = record_demos(task, n, tmp / "dataset", repo_id=f"local/{name}_{task}", split=p.demo_split,
                                   seed_offset=seed_offset, image_size=p.image_size, episode_length=p.episode_length,
                                   progress=False)
            return {k: v for k, v in summary.items() if k in ("episodes", "mean_length", "failed_seeds")}

        return self._stage(f"{name}:{task}", self._task_dir(task, deployed=False) / name, inputs, build)

    # 2. ---------------------------------------------------------------------------------------------------
    def base(self, task: str, demos: StageResult) -> StageResult:
        p = self.preset
        if p.shipped_base:  # the package's trained base (shipped_base.py), not one trained on this run's demos
            from .shipped_base import install_shipped_base, shipped_base_inputs

            return self._stage(f"base:{task}", self._task_dir(task, deployed=False) / "base",
                               shipped_base_inputs(task), lambda tmp: install_shipped_base(task, tmp / "model"))
        inputs = {"demos": demos.key, "steps": p.base_steps, "batch": p.base_batch, "seed": p.training_seeds[0],
                  "config": _file_hash(self.base_config)}
        extra = self.base_train_args()
        if extra:  # only then: the insertion sim's base keys stay what they were
            inputs["train_args"] = extra

        def build(tmp: Path) -> dict:
            # The cosine schedule decays over the run's own length, whatever the preset's step count.
            ckpt = lerobot_train(tmp, demos.path / "dataset", p.base_steps, p.base_batch,
                                 [f"--config_path={self.base_config}", f"--policy.scheduler_decay_steps={p.base_steps}",
                                  *extra],
                                 p.training_seeds[0], "train_base")
            (tmp / "model").symlink_to(ckpt.relative_to(tmp))
            return {"checkpoint": str(ckpt.relative_to(tmp))}

        return self._stage(f"base:{task}", self._task_dir(task, deployed=False) / "base", inputs, build)

    def deployed_base(self, task: str, base: StageResult) -> StageResult:
        """The trained base as every method deploys it: the same weights, sampling with the preset's flow steps.

        `num_inference_steps` only changes sampling, so this is a config edit over links to the trained files, not
        a retraining; the base stage's own checkpoint keeps the config it was trained with.
        """
        p = self.preset
        inputs = {"base": base.key, "flow_steps": p.flow_steps}

        def build(tmp: Path) -> dict:
            return {"checkpoint": str(write_deployed_checkpoint(base.path / "model", tmp / "model", p.flow_steps))}

        return self._stage(f"deployed_base:{task}", self._task_dir(task, deployed=False) / "deployed_base", inputs, build)

    # 3. ---------------------------------------------------------------------------------------------------
    def takeovers(self, task: str, base: StageResult, n_episodes: int | None = None, name: str = "takeovers",
                  max_takeovers: int | None = None, seed_offset: int = 0, require_takeover: bool = True
                  ) -> StageResult:
        from lerobot_prefflow.rollout.gate import CORRECTION_EXPERT_PARAMS, GateConfig
        from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
        from lerobot_prefflow.rollout.recording import record_takeovers
        from lerobot_prefflow.sim import make_env

        p = self.preset
        n = n_episodes or p.takeover_episodes
        inputs = {"base": base.key, "deploy": deploy_fingerprint(task, p.deploy_split), "episodes": n,
                  "max_takeovers": max_takeovers,
                  "seed_offset": seed_offset, "require_takeover": require_takeover, "drift_after": p.gate_drift_after,
                  "image_size": p.image_size, "episode_length": p.episode_length}
        if max_takeovers != 0:  # the correcting human's behaviour is part of what the episodes record
            inputs["correction_expert"] = asdict(CORRECTION_EXPERT_PARAMS)

        def build(tmp: Path) -> dict:
            env = make_env(task, p.deploy_split, p.image_size, p.episode_length)
            try:
                policy = LeRobotPolicyAdapter(base.path / "model", env_config_for(task, p.deploy_split, p.image_size,
                                                                                   p.episode_length))
                gate = GateConfig()
                if max_takeovers is not None:
                    gate.max_takeovers = max_takeovers
                if p.gate_drift_after is not None:
                    gate.drift_after = p.gate_drift_after
                summary = record_takeovers(policy, task, n, tmp / "dataset", repo_id=f"local/{name}_{task}",
                                           split=p.deploy_split,
                                           image_size=p.image_size, episode_length=p.episode_length,
                                           gate_cfg=gate, seed_offset=seed_offset, progress=False, env=env,
                                           require_takeover=require_takeover)
            finally:
                env.close()
            return {k: v for k, v in summary.items() if k != "per_episode"}

        return self._stage(f"{name}:{task}", self._task_dir(task) / name, inputs, build)

    # 4. ---------------------------------------------------------------------------------------------------
    def pairs(self, task: str, base: StageResult, takeovers: StageResult, demos: StageResult,
              name: str = "pairs") -> StageResult:
        k = self.scored_steps
        inputs = {"base": base.key, "takeovers": takeovers.key, "demos": demos.key, "k": k}

        def build(tmp: Path) -> dict:
            out = tmp / "dataset"
            # Each recording's own repo id (`local/<stage folder>_<task>`): prefflow-tune tells episodes apart by it.
            run_script([str(BIN / "prefflow-pairs"), f"--takeovers.repo_id=local/{takeovers.path.name}_{task}",
                        f"--takeovers.root={takeovers.path / 'dataset'}",
                        f"--demos.repo_id=local/{demos.path.name}_{task}", f"--demos.root={demos.path / 'dataset'}",
                        f"--policy.path={base.path / 'model'}", f"--output.repo_id=local/{name}_{task}",
                        f"--output.root={out}", f"--scored_steps={k}"], tmp / "pairs.log")
            return _pairs_counts(out)

        return self._stage(f"{name}:{task}", self._task_dir(task) / name, inputs, build)

    def rank_features(self, task: str, scorers: dict[str, StageResult], heldout: StageResult,
                      seed: int) -> StageResult:
        """`prefflow-tune --rank_features`: the scorers (one per feature source) ranked by Bradley–Terry loss on
        held-out pairs; `info["best"]` names the variant with the lowest loss. No rollout."""
        inputs = {"scorers": {v: r.key for v, r in scorers.items()}, "heldout": heldout.key}

        def build(tmp: Path) -> dict:
            by_path = {str((r.path / "model").resolve()): v for v, r in scorers.items()}
            run_script([str(BIN / "prefflow-tune"), *(f"--policy.path={path}" for path in by_path),
                        "--rank_features", f"--holdout.root={heldout.path / 'dataset'}", "--progress=false",
                        "--policy.device=cpu", f"--save={tmp / 'tune.json'}"], tmp / "rank.log")
            ranked = json.loads((tmp / "tune.json").read_text())["ranking"]
            ranking = [{**r, "variant": by_path[r["scorer"]]} for r in ranked]
            (tmp / "ranking.json").write_text(json.dumps(ranking, indent=2, default=str))
            return {"best": ranking[0]["variant"],
                    "ranking": [{k: r[k] for k in ("variant", "feature_source", "pair_accuracy", "bt_loss")}
                                for r in ranking]}

        return self._stage(f"rank:{task}:s{seed}", self._task_dir(task) / "tuned" / f"rank_s{seed}", inputs, build)

    def tune(self, task: str, scorer: StageResult, heldout: StageResult, label: str, seed: int,
             schedules: tuple[str, ...] = ("constant",)) -> StageResult:
        """`prefflow-tune --write` on a copy of `scorer`'s checkpoint with the held-out pairs: λ (and the
        schedule) chosen from takeovers the scorer never trained on, no rollout; `model` is that copy, whose config
        holds the choice, so it deploys as a user's would with no flag."""
        p = self.preset
        lambdas = ",".join(f"{lam:g}" for lam in p.guidance_grid)
        inputs = {"scorer": scorer.key, "heldout": heldout.key, "lambdas": lambdas, "schedules": list(schedules)}

        def build(tmp: Path) -> dict:
            model = tmp / "model"
            shutil.copytree((scorer.path / "model").resolve(), model)
            run_script([str(BIN / "prefflow-tune"), f"--policy.path={model}",
                        f"--holdout.root={heldout.path / 'dataset'}", f"--lambdas={lambdas}",
                        f"--schedules={','.join(schedules)}", "--write", "--progress=false", "--policy.device=cpu"],
                       tmp / "tune.log")
            record = json.loads((model / "tuning.json").read_text())
            config = json.loads((model / "config.json").read_text())
            return {"guidance": config["guidance"], "record": record.get("choice", record.get("chosen"))}

        return self._stage(f"tune:{task}:{label}:s{seed}", self._task_dir(task) / "tuned" / f"{label}_s{seed}",
                           inputs, build)

    # 5. ---------------------------------------------------------------------------------------------------
    def scorer(self, task: str, base: StageResult, pairs: StageResult, variant: str, seed: int,
               episodes: list[int] | None = None, label: str | None = None,
               overrides: dict | None = None) -> StageResult:
        """A scorer trained with `SCORER_VARIANTS[variant]`'s overrides (or `overrides`, named `variant`)."""
        p = self.preset
        overrides = SCORER_VARIANTS[variant] if overrides is None else overrides
        label = label or variant
        inputs = {"base": base.key, "pairs": pairs.key, "variant": overrides, "steps": p.scorer_steps,
                  "batch": p.scorer_batch, "seed": seed, "episodes": episodes, "config": _file_hash(SCORER_CONFIG)}

        def build(tmp: Path) -> dict:
            from .label_flips import LABEL_FLIP_KEYS, write_label_flipped_pairs

            types = [VARIANT_TYPES[k] for k, v in overrides.items() if k in VARIANT_TYPES and v]
            config = typed_config(SCORER_CONFIG, tmp / "scorer_config.json", *types) if types else SCORER_CONFIG
            args = [f"--config_path={config}", f"--policy.base_path={(base.path / 'model').resolve()}",
                    f"--policy.feature_cache_dir={self.workdir.resolve() / 'feature_cache'}"]
            args += [f"--policy.{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in overrides.items()
                     if k not in LABEL_FLIP_KEYS and k not in VARIANT_TYPES]
            if episodes is not None:
                args.append(f"--dataset.episodes=[{','.join(map(str, episodes))}]")
            dataset, flips = pairs.path / "dataset", None
            if overrides.get("label_flip_fraction"):  # the randomised-label control: train on a flipped copy
                flips = write_label_flipped_pairs(dataset, tmp / "flipped" / "dataset",
                                                  overrides["label_flip_fraction"], overrides.get("label_flip_seed", 0))
                dataset = tmp / "flipped" / "dataset"
            ckpt = lerobot_train(tmp, dataset, p.scorer_steps, p.scorer_batch, args, seed, "train",
                                 threads=SCORER_THREADS)
            (tmp / "model").symlink_to(ckpt.relative_to(tmp))
            info = {"checkpoint": str(ckpt.relative_to(tmp)), "final_metrics": _last_metrics(tmp / "train.log")}
            if flips is not None:
                info["label_flips"] = {k: v for k, v in flips.items() if k != "flipped_indices"}
            return info

        return self._stage(f"scorer:{task}:{label}:s{seed}", self._task_dir(task) / "scorers" / f"{label}_s{seed}",
                           inputs, build)

    # 6. ---------------------------------------------------------------------------------------------------
    def intervention_bc(self, task: str, base: StageResult, takeovers: StageResult, demos: StageResult,
                        seed: int, lr: float | None = None) -> StageResult:
        """The base fine-tuned on the takeover segments (with the demos when `Preset.bc_mix_demos`).

        `lr` None: the base config's schedule, one checkpoint after `bc_steps` (the 1-step benchmark's baseline).
        Otherwise a constant learning rate `lr` (no warm-up, no decay) with a checkpoint at every step count of
        `Preset.bc_steps_grid`, so the steps of the grid cost one training: `model_<steps>` each.
        """
        from .datasets import intervention_bc_dataset

        p = self.preset
        grid = sorted(p.bc_steps_grid) if lr is not None else [p.bc_steps]
        inputs = {"base": base.key, "takeovers": takeovers.key, "steps": p.bc_steps, "seed": seed}
        if lr is not None or p.bc_mix_demos:  # the original single-run stage keeps its key
            inputs.update(lr=lr, steps=grid, mix_demos=p.bc_mix_demos, demos=demos.key)

        def build(tmp: Path) -> dict:
            info = intervention_bc_dataset(takeovers.path / "dataset", tmp / "dataset",
                                           stats_from=demos.path / "dataset",
                                           mix_demos=demos.path / "dataset" if p.bc_mix_demos else None)
            args = [f"--policy.path={(base.path / 'model').resolve()}"]
            if lr is not None:
                args += [f"--policy.optimizer_lr={lr}", "--policy.scheduler_warmup_steps=0",
                         f"--policy.scheduler_decay_steps={grid[-1]}", f"--policy.scheduler_decay_lr={lr}"]
            ckpt = lerobot_train(tmp, tmp / "dataset", grid[-1], p.base_batch, args, seed, "train_bc",
                                 save_every=math.gcd(*grid) if len(grid) > 1 else None)
            (tmp / "model").symlink_to(ckpt.relative_to(tmp))
            for steps in grid:
                (tmp / f"model_{steps}").symlink_to(Path("train") / "checkpoints" / f"{steps:06d}" / "pretrained_model")
            return {**info, "lr": lr, "steps_grid": grid}

        suffix = "" if lr is None else f"_lr{lr:g}"
        return self._stage(f"bc:{task}:s{seed}{suffix}",
                           self._task_dir(task) / "baselines" / f"interv_bc_s{seed}{suffix}", inputs, build)

    def flowdagger(self, task: str, base: StageResult, pairs: StageResult, seed: int) -> StageResult:
        """The FlowDAgger baseline (policies/flowdagger): a steering network trained on the pairs' human chunks,
        inverted through the frozen base's sampler; the same takeovers, steps and batch as the scorer."""
        p = self.preset
        inputs = {"base": base.key, "pairs": pairs.key, "steps": p.scorer_steps, "batch": p.scorer_batch,
                  "seed": seed, "policy": "flowdagger"}

        def build(tmp: Path) -> dict:
            ckpt = lerobot_train(tmp, pairs.path / "dataset", p.scorer_steps, p.scorer_batch,
                                 ["--policy.type=flowdagger", f"--policy.base_path={(base.path / 'model').resolve()}"],
                                 seed, "train_flowdagger", threads=SCORER_THREADS)
            (tmp / "model").symlink_to(ckpt.relative_to(tmp))
            return {"checkpoint": str(ckpt.relative_to(tmp)),
                    "final_metrics": _last_metrics(tmp / "train_flowdagger.log")}

        return self._stage(f"flowdagger:{task}:s{seed}", self._task_dir(task) / "baselines" / f"flowdagger_s{seed}",
                           inputs, build)

    def rollouts(self, task: str, base: StageResult) -> list[tuple[StageResult, list[int]]]:
        """Frozen-base rollouts in waves until `failed_rollouts` of them have failed, or the cap is reached.

        Wave 0 rolls out twice the failures wanted. A strong base fails rarely, so each later wave is sized from
        the failure rate seen so far (with a margin) and starts where the previous one's seeds ended; every wave
        is its own cached stage. Returns each wave with the failed episodes kept from it (in seed order).
        """
        p = self.preset
        wanted, cap = p.failed_rollouts, max(p.failed_rollouts * QGF_ROLLOUT_CAP_FACTOR, 4)
        kept, episodes, failures = [], 0, 0
        size = max(p.failed_rollouts * 2, 4)
        while True:
            name = "rollouts" if not kept else f"rollouts_w{len(kept)}"  # wave 0 keeps its original stage
            wave = self.takeovers(task, base, n_episodes=size, name=name, max_takeovers=0,
                                  seed_offset=QGF_ROLLOUT_SEED_OFFSET + episodes, require_takeover=False)
            per_episode = json.loads((wave.path / "dataset" / "meta" / "prefflow_takeovers.json").read_text())
            failed = [i for i, ep in enumerate(per_episode["per_episode"]) if not ep["success"]][: wanted - failures]
            kept.append((wave, failed))
            episodes, failures = episodes + size, failures + len(failed)
            if failures >= wanted or episodes >= cap:
                return kept
            rate = max(failures / episodes, 1 / episodes)  # no failure yet: size the wave as if one had failed
            size = min(cap - episodes, max(4, math.ceil(1.25 * (wanted - failures) / rate)))

    def qgf(self, task: str, base: StageResult, demos: StageResult, seed: int) -> StageResult:
        from .datasets import outcome_dataset

        p = self.preset
        kept = self.rollouts(task, base)
        # One wave keeps the key a single-wave run has always had, so its cached critic stays valid.
        wave_keys = kept[0][0].key if len(kept) == 1 else [wave.key for wave, _ in kept]
        inputs = {"base": base.key, "demos": demos.key, "rollouts": wave_keys, "steps": p.scorer_steps,
                  "seed": seed, "config": _file_hash(SCORER_CONFIG)}

        def build(tmp: Path) -> dict:
            sources = [(demos.path / "dataset", 1.0, None), *((w.path / "dataset", 0.0, f) for w, f in kept if f)]
            info = outcome_dataset(sources, tmp / "dataset", scored_steps=self.scored_steps)
            args = [f"--config_path={typed_config(SCORER_CONFIG, tmp / 'qgf_config.json', 'qgf')}",
                    f"--policy.base_path={(base.path / 'model').resolve()}",
                    f"--policy.feature_cache_dir={self.workdir.resolve() / 'feature_cache'}"]
            ckpt = lerobot_train(tmp, tmp / "dataset", p.scorer_steps, p.scorer_batch, args, seed, "train_qgf",
                                 threads=SCORER_THREADS)
            (tmp / "model").symlink_to(ckpt.relative_to(tmp))
            return {**info, "failed_rollouts_used": sum(len(f) for _, f in kept),
                    "rollout_episodes": sum(wave.info.get("episodes", 0) for wave, _ in kept),
                    "rollout_waves": len(kept)}

        return self._stage(f"qgf:{task}:s{seed}", self._task_dir(task) / "baselines" / f"qgf_s{seed}", inputs,
                           build)

    # 7. ---------------------------------------------------------------------------------------------------
    def evaluate(self, task: str, model: StageResult, label: str, purpose: str, n_episodes: int,
                 overrides: dict | None = None, checkpoint: str = "model") -> StageResult:
        """Success on `n_episodes` seeds of `purpose` (validation or evaluation) with config `overrides`;
        `checkpoint`: which of the stage's checkpoints (e.g. Intervention BC's `model_<steps>`)."""
        from lerobot_prefflow.rollout.evaluation import evaluate_batched
        from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, env_config_for
        from lerobot_prefflow.sim import make_env
        from lerobot_prefflow.sim.seeds import episode_seeds

        from .controls import split_controls

        p = self.preset
        overrides = overrides or {}
        batch_size = max(1, min(p.eval_batch_size, n_episodes))
        inputs = {"model": model.key, "deploy": deploy_fingerprint(task, p.deploy_split), "purpose": purpose,
                  "episodes": n_episodes,
                  "overrides": overrides, "episode_length": p.episode_length, "batch_size": batch_size}
        if checkpoint != "model":
            inputs["checkpoint"] = checkpoint
        tag = "_".join(f"{k}{override_tag(v)}" for k, v in sorted(overrides.items())) or "default"
        tag += "" if checkpoint == "model" else f"_{checkpoint}"

        def build(tmp: Path) -> dict:
            envs = [make_env(task, p.deploy_split, p.image_size, p.episode_length) for _ in range(batch_size)]
            try:
                config_overrides, wrap = split_controls(overrides)  # Table IV's controls wrap the policy
                adapter = LeRobotPolicyAdapter(model.path / checkpoint, env_config_for(task, p.deploy_split,
                                                                                     p.image_size, p.episode_length),
                                               overrides=config_overrides, wrap=wrap)
                guided = adapter.policy.record_guidance_stats() if isinstance(adapter.policy.config, PrefflowConfig) else []
                start = time.time()
                result = evaluate_batched(adapter, task, episode_seeds(purpose, n_episodes), envs)
                result["wall_s"] = round(time.time() - start, 1)
                result["grad_norm_per_flow_step"] = mean_grad_norm_per_flow_step(guided)
            finally:
                for env in envs:
                    env.close()
            (tmp / "result.json").write_text(json.dumps(result, indent=2))
            return {"success_rate": result["success_rate"], "successes": int(sum(result["successes"])),
                    "episodes": n_episodes}

        return self._stage(f"eval:{task}:{label}:{purpose}", self._task_dir(task) / "evals" / f"{label}_{purpose}_{tag}",
                           inputs, build)


def override_tag(value) -> str:
    """An override in a folder name: a list (the constant correction's offset) as a short hash, no spaces."""
    return hashlib.sha256(json.dumps(value).encode()).hexdigest()[:8] if isinstance(value, list) else str(value)


def _logged(build):
    """`build` with everything it prints in `<stage folder>/stage.log` (kept beside a failed stage's files too)."""
    def logged(tmp: Path) -> dict | None:
        log = tmp / "stage.log"
        try:
            with output_to(log):
                return build(tmp)
        except Exception as err:
            raise RuntimeError(f"{err}\n(the stage's output: {log})") from err

    return logged
