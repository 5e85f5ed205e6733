"""The benchmark's stages on Meta-World (`prefflow-bench --preset=metaworld --tasks=<any v3 task>`).

The insertion benchmark's `Benchmark` with the three stages that touch a simulator replaced; everything else (the
base's `lerobot-train`, `prefflow-pairs`, the scorer's and FlowDAgger's `lerobot-train`, the caching) is its own:

- demos: Meta-World's scripted expert (LeRobot's `TASK_POLICY_MAPPING`) on the `demos` seed range, recorded with
  LeRobot's dataset writer (metaworld/recording.py);
- takeovers: the frozen base driving, the expert taking over on FlowDAgger's disagreement trigger
  (metaworld/expert.py, `DisagreementTakeover`), recorded in DAgger's `intervention` schema;
- evaluations: `lerobot-eval --env.type=prefflow_metaworld`, each method's config overrides as `--policy.*` flags,
  on `episode_seeds(purpose, n)` (lerobot-eval seeds episode i with `--seed` + i). Table IV's constant correction
  (`controls=true`) is a checkpoint of its own, written in its evaluation's stage folder: the scorer's with
  `inference_mode=base` and a postprocessor that adds the offset (policies/action_offset.py). The shuffled-context
  control wraps a loaded policy in-process, which lerobot-eval cannot, and is not run here.

Seeds use the insertion benchmark's disjoint ranges (sim/seeds.py): demos, takeovers, validation and the reported
evaluations never share an episode. No task-specific code: the task is a name LeRobot's Meta-World table knows.
"""

from __future__ import annotations

import importlib.metadata
import json
import time
from pathlib import Path

from lerobot_prefflow import metaworld as mw
from lerobot_prefflow.package_data import config_file

from .controls import CONTROL_KEYS, constant_correction_of
from .pipeline import Benchmark, override_tag
from .runner import BIN, run_script
from .stages import StageResult

BASE_CONFIG = config_file("metaworld/base_pi05_small.json")
# Seeds tried per episode wanted: the expert fails a few tasks' seeds, and the base needs no takeover on some.
ATTEMPTS_FACTOR = 3


def env_fingerprint(preset) -> dict:
    """What a Meta-World episode depends on beyond its seed and the policy: the packages that simulate and render
    it, and the render settings (a cached stage is rebuilt when one changes)."""
    from lerobot_prefflow.metaworld.configuration import PrefFlowMetaworldEnvConfig

    defaults = PrefFlowMetaworldEnvConfig.__dataclass_fields__
    return {"env": "prefflow_metaworld", "image_size": preset.image_size, "episode_length": preset.episode_length,
            **{name: defaults[name].default for name in ("camera_name", "shadow_size", "offscreen_samples")},
            **{pkg: importlib.metadata.version(pkg) for pkg in ("metaworld", "mujoco", "lerobot")}}


def env_config(task: str, preset):
    """`--env.type=prefflow_metaworld` as the preset runs it (what the base's processors are built against)."""
    from lerobot_prefflow.metaworld.configuration import PrefFlowMetaworldEnvConfig

    kwargs = {} if preset.episode_length is None else {"episode_length": preset.episode_length}
    return PrefFlowMetaworldEnvConfig(task=task, image_size=preset.image_size, **kwargs)


def lerobot_eval_command(model: Path, task: str, preset, start_seed: int, n_episodes: int, batch_size: int,
                         output_dir: Path, overrides: dict | None = None) -> list[str]:
    """The `lerobot-eval` command line of one evaluation; `overrides` are policy config fields
    (`{"guidance.weight": 0.5}` → `--policy.guidance.weight=0.5`)."""
    from lerobot_prefflow.rollout.policy import cli_overrides

    overrides = overrides or {}
    controls = sorted(set(overrides) & set(CONTROL_KEYS))
    if controls:  # they wrap a loaded policy in this process (experiments/controls.py); lerobot-eval cannot
        raise ValueError(f"{', '.join(controls)}: lerobot-eval loads the policy itself, so a control that wraps it "
                         "cannot be a flag; the constant correction is a checkpoint of its own "
                         "(`write_constant_correction_checkpoint`), and the shuffled context is not run on Meta-World")
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={Path(model).resolve()}", "--policy.device=cpu",
           "--env.type=prefflow_metaworld", f"--env.task={task}", f"--env.image_size={preset.image_size}",
           f"--eval.n_episodes={n_episodes}", f"--eval.batch_size={batch_size}", f"--seed={start_seed}",
           f"--output_dir={output_dir}"]
    if preset.episode_length is not None:
        cmd.append(f"--env.episode_length={preset.episode_length}")
    return cmd + [f"--policy.{arg[2:]}" for arg in cli_overrides(overrides)]


def read_eval_info(path: Path) -> dict:
    """`lerobot-eval`'s eval_info.json as the benchmark's result: every episode's seed and success."""
    info = json.loads(Path(path).read_text())
    episodes = [e for task in info["per_task"] for e in task["metrics"]["per_episode"]]
    seeds, successes = [int(e["seed"]) for e in episodes], [bool(e["success"]) for e in episodes]
    return {"seeds": seeds, "successes": successes, "success_rate": sum(successes) / len(successes),
            "pc_success_ci95": info["overall"].get("pc_success_ci95"),
            "videos": [str(Path(v).relative_to(Path(path).parent)) for v in info["overall"].get("video_paths", [])
                       if Path(v).is_relative_to(Path(path).parent)]}


def deployed_checkpoint(model: Path, overrides: dict, tmp: Path) -> tuple[Path, dict]:
    """What lerobot-eval loads for `overrides`: (`model`, `overrides`), or with the constant correction's keys a
    checkpoint written at `tmp / "model"` whose postprocessor adds the offset, and the other overrides."""
    from lerobot_prefflow.policies.action_offset import write_constant_correction_checkpoint

    constant = constant_correction_of(overrides)
    if constant is None:
        return model, overrides
    rest = {k: v for k, v in overrides.items() if k not in ("action_offset", "action_offset_scale")}
    return write_constant_correction_checkpoint(model, tmp / "model", *constant), rest


class MetaworldBenchmark(Benchmark):
    """`Benchmark` on LeRobot's Meta-World env; `preset.tasks` are Meta-World v3 task names."""

    base_config = BASE_CONFIG  # the sim's, without camera dropout: Meta-World's objects are seen only by the camera
    supported_controls = ("constant",)  # through lerobot-eval: the shuffled context wraps the policy in-process

    def base_train_args(self) -> list[str]:
        # The base sees the images at the preset's size: without this its config's 64 × 64 would resize them back.
        s = self.preset.image_size
        return [f"--policy.image_resolution=[{s},{s}]", *Benchmark.base_train_args(self)]

    def _task_dir(self, task: str, deployed: bool = True) -> Path:
        return self.workdir / task  # one simulator setting per task: no split folders

    def demos(self, task: str) -> StageResult:
        from lerobot_prefflow.metaworld.recording import record_demos
        from lerobot_prefflow.sim.seeds import episode_seeds

        p = self.preset
        inputs = {"task": task, "demos": p.demos, **env_fingerprint(p)}

        def build(tmp: Path) -> dict:
            summary = record_demos(task, episode_seeds("demos", p.demos * ATTEMPTS_FACTOR), p.demos, tmp / "dataset",
                                   image_size=p.image_size, episode_length=p.episode_length,
                                   repo_id=f"local/demos_{task}")
            return {k: summary[k] for k in ("episodes", "mean_length", "failed_seeds", "seeds")}

        return self._stage(f"demos:{task}", self._task_dir(task) / "demos", inputs, build)

    def takeovers(self, task: str, base: StageResult, n_episodes: int | None = None, name: str = "takeovers",
                  max_takeovers: int | None = None, seed_offset: int = 0, require_takeover: bool = True
                  ) -> StageResult:
        from lerobot_prefflow.metaworld.recording import record_takeovers
        from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter
        from lerobot_prefflow.sim.seeds import episode_seeds

        if max_takeovers is not None:  # QGF's failed rollouts: not part of the Meta-World protocol
            raise ValueError("Meta-World takeovers have no max_takeovers (QGF's rollouts); set baselines=false")
        p = self.preset
        n = n_episodes or p.takeover_episodes
        takeover = {"threshold": p.takeover_threshold, "hold_steps": p.takeover_hold_steps}
        inputs = {"base": base.key, "episodes": n, "seed_offset": seed_offset, "require_takeover": require_takeover,
                  "takeover": takeover, **env_fingerprint(p)}

        def build(tmp: Path) -> dict:
            policy = LeRobotPolicyAdapter(base.path / "model", env_config(task, p))
            seeds = episode_seeds("takeovers", n * (ATTEMPTS_FACTOR if require_takeover else 1), seed_offset)
            summary = record_takeovers(policy, task, seeds, n, tmp / "dataset", takeover, image_size=p.image_size,
                                       episode_length=p.episode_length, require_takeover=require_takeover,
                                       repo_id=f"local/{name}_{task}")
            return {k: v for k, v in summary.items() if k != "per_episode"}

        return self._stage(f"{name}:{task}", self._task_dir(task) / name, inputs, build)

    def evaluate(self, task: str, model: StageResult, label: str, purpose: str, n_episodes: int,
                 overrides: dict | None = None, checkpoint: str = "model") -> StageResult:
        from lerobot_prefflow.sim.seeds import episode_seeds

        p = self.preset
        overrides = overrides or {}
        batch_size = max(1, min(p.eval_batch_size, n_episodes))
        seeds = episode_seeds(purpose, n_episodes)
        inputs = {"model": model.key, "checkpoint": checkpoint, "purpose": purpose, "episodes": n_episodes,
                  "overrides": overrides, "batch_size": batch_size, **env_fingerprint(p)}
        tag = "_".join(f"{k}{override_tag(v)}" for k, v in sorted(overrides.items())) or "default"
        tag += "" if checkpoint == "model" else f"_{checkpoint}"
        folder = self._task_dir(task) / "evals" / f"{label}_{purpose}_{tag}"

        def build(tmp: Path) -> dict:
            deployed, flags = deployed_checkpoint(model.path / checkpoint, overrides, tmp)
            cmd = lerobot_eval_command(deployed, task, p, seeds[0], n_episodes, batch_size, tmp / "eval", flags)
            start = time.time()
            run_script(cmd, tmp / "eval.log")
            command = cmd[1:]
            if deployed.is_relative_to(tmp):  # written here: named where it stays once the stage is in place
                command = [a.replace(str(deployed.resolve()), str(folder / "model")) for a in command]
            result = {**read_eval_info(tmp / "eval" / "eval_info.json"), "task": task, "purpose": purpose,
                      "batch_size": batch_size, "wall_s": round(time.time() - start, 1), "command": command}
            if result["seeds"] != seeds:
                raise RuntimeError(f"lerobot-eval ran seeds {result['seeds'][:3]}…, not {seeds[:3]}…")
            (tmp / "result.json").write_text(json.dumps(result, indent=2))
            return {"success_rate": result["success_rate"], "successes": int(sum(result["successes"])),
                    "episodes": n_episodes}

        return self._stage(f"eval:{task}:{label}:{purpose}", folder, inputs, build)


def check_ready(preset) -> tuple[str, ...]:
    """The preset's tasks as LeRobot names them, or the error a user sees before any work: an unknown task (the
    valid ones listed), Meta-World missing (the extra named), a MuJoCo it cannot build its envs on (the pin named)."""
    tasks = tuple(mw.canonical_task(t) for t in preset.tasks)
    mw.check_installed()
    return tasks
