"""Scripted takeovers: a frozen policy drives, a deterministic gate hands control to the scripted expert.

The recorded episodes follow ``lerobot-rollout --strategy.type=dagger --strategy.record_autonomous=true``
(lerobot/rollout/context.py and rollout/strategies/dagger.py, LeRobot 0.6): every control step is a frame with the
demo observation keys, ``action`` = the action executed on that step (the policy's while autonomous, the expert's
while correcting) and ``intervention`` = bool (1,), True on correction frames. The policy's proposal during a
correction is not recorded (DAgger does not record it either); regenerate robot chunks offline from the frames.

Gate (privileged state, deterministic): take over when
  (a) ``misaligned``: the tip is within ``near_height`` above the board, within ``near_lateral`` of the port,
      not in the port, moving down or touching, and misaligned beyond the clearance;
  (b) ``jammed``: pressing on something (wrist fz > ``jam_force``) with less than ``jam_progress`` of depth
      progress over ``jam_window`` steps and not seated;
  (c) ``drift``: the tip leaves the safe box (near the workspace edge, or, after ``drift_after`` steps, farther
      than ``drift_lateral`` from the port or higher than ``drift_height``).
The expert starts ``reaction_delay`` steps after the trigger (the policy keeps acting meanwhile), corrects for at
least ``min_segment`` steps, and hands back when the peg is engaged in the port (depth >= ``handback_depth``,
aligned) or after ``max_segment`` steps; the policy is then ``reset()`` (it replans from the new state).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from lerobot_prefflow.guidance_config import renamed_flags_error
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
from lerobot_prefflow.sim.expert import ExpertParams, ScriptedExpert, expert_seed
from lerobot_prefflow.sim.scene import WORKSPACE_HI, WORKSPACE_LO
from lerobot_prefflow.sim.tasks import TaskSpec


class Policy(Protocol):
    """What the recorder drives: ``reset()`` at episode start and after each handback, ``act(obs) -> (4,)``."""

    def reset(self) -> None: ...

    def act(self, obs: dict, task: str) -> np.ndarray: ...


@dataclass
class GateConfig:
    near_height: float = 0.004
    near_lateral: float = 0.02
    jam_force: float = 3.0
    jam_window: int = 12
    jam_progress: float = 0.0005
    edge_margin: float = 0.005
    drift_after: int = 90
    drift_lateral: float = 0.03
    drift_height: float = 0.07
    reaction_delay: int = 6
    min_segment: int = 15
    max_segment: int = 150
    handback_depth: float = 0.003
    cooldown: int = 5
    max_takeovers: int = 6


# A correcting human is more careful than a demonstrating one: slower moves, same precision. And local: they
# nudge the peg over the port a few millimetres up rather than pulling back to the demo's 15 mm hover, so the
# correction differs from the robot's chunk where the robot was wrong (where, not whether, to go down).
CORRECTION_EXPERT_PARAMS = ExpertParams(v_free=0.05, v_descend=0.02, v_insert=0.015, w_yaw=0.6, dwell_steps=10,
                                        hover=0.004, lift=0.003)


class TakeoverGate:
    def __init__(self, spec: TaskSpec, cfg: GateConfig | None = None):
        self.spec = spec
        self.cfg = cfg or GateConfig()
        self.reset()

    def reset(self) -> None:
        self._depths: list[float] = []

    def observe(self, state: dict) -> None:
        self._depths.append(float(state["insertion_depth"]))

    def check(self, state: dict, step: int) -> str | None:
        """The takeover reason for this state, or None. Call :meth:`observe` every step first."""
        c, spec = self.cfg, self.spec
        depth = state["insertion_depth"]
        height = -depth
        seated = depth >= spec.depth - spec.seat_tolerance
        if state["is_success"] or seated:
            return None
        in_port = depth > 0.0005 and state["misalignment"] <= spec.clearance + 3e-4
        vz = float(state["tip_vel"][2])
        touching = float(state["wrist_force"][2]) > c.jam_force
        if (not in_port and height < c.near_height and state["lateral_err"] < c.near_lateral
                and state["misalignment"] > spec.clearance and (vz < 0.0 or touching)):
            return "misaligned"
        h = self._depths
        if touching and len(h) > c.jam_window and h[-1] - h[-1 - c.jam_window] < c.jam_progress:
            return "jammed"
        tip = state["tip_pos"]
        lo, hi = WORKSPACE_LO[:3] + c.edge_margin, WORKSPACE_HI[:3] - c.edge_margin
        if np.any(tip[:2] < lo[:2]) or np.any(tip[:2] > hi[:2]) or tip[2] > hi[2]:
            return "drift"
        if step >= c.drift_after and (state["lateral_err"] > c.drift_lateral or height > c.drift_height):
            return "drift"
        return None


@dataclass
class EpisodeStats:
    seed: int
    success: bool
    steps: int
    takeovers: int
    takeover_steps: int
    takeover_seconds: float
    reasons: list[str] = field(default_factory=list)
    segments: list[tuple[int, int]] = field(default_factory=list)  # [start, end) frame indices


def run_takeover_episode(env, policy: Policy, seed: int, gate_cfg: GateConfig | None = None,
                         expert_params: ExpertParams | None = None, on_frame=None) -> EpisodeStats:
    """One episode: ``policy`` drives, the gate hands over to the expert. ``on_frame(obs, action, intervention)``
    gets the observation *before* each step and the action the env actually applied on it."""
    base = env.unwrapped
    spec = base.spec_task
    cfg = gate_cfg or GateConfig()
    fps = base.metadata["render_fps"]
    obs, info = env.reset(seed=seed)
    policy.reset()
    if hasattr(policy, "seed"):  # a sampling policy draws its noise from the episode's seed: reruns are identical
        policy.seed(seed)
    gate = TakeoverGate(spec, cfg)
    expert = ScriptedExpert(spec, seed=expert_seed(seed), params=expert_params or CORRECTION_EXPERT_PARAMS, fps=fps)
    human, pending, pending_reason, seg_start, last_end = False, None, None, 0, -10**9
    reasons, segments = [], []
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        state = base.privileged_state()
        gate.observe(state)
        if not human:
            if (pending is None and len(segments) < cfg.max_takeovers and steps - last_end >= cfg.cooldown):
                reason = gate.check(state, steps)
                if reason is not None:
                    pending, pending_reason = steps + cfg.reaction_delay, reason
            if pending is not None and steps >= pending:
                human, seg_start, pending = True, steps, None
                reasons.append(pending_reason)
                expert.takeover(state)
        action = expert.act(state) if human else policy.act(obs, base.task_description)
        prev_obs = obs
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if on_frame is not None:
            on_frame(prev_obs, base.target.astype(np.float32), human)
        if human:
            seg_len = steps - seg_start
            st = base.privileged_state()
            engaged = st["insertion_depth"] >= cfg.handback_depth and st["misalignment"] <= spec.clearance + 3e-4
            if (seg_len >= cfg.min_segment and engaged) or seg_len >= cfg.max_segment or terminated or truncated:
                segments.append((seg_start, steps))
                human, last_end = False, steps
                if not (terminated or truncated):
                    policy.reset()
                    gate.reset()
    to_steps = sum(e - s for s, e in segments)
    return EpisodeStats(seed=seed, success=bool(info["is_success"]), steps=steps, takeovers=len(segments),
                        takeover_steps=to_steps, takeover_seconds=to_steps / fps, reasons=reasons, segments=segments)


# ------------------------------------------------------------------ policies
class BiasedScriptedPolicy:
    """A stand-in "frozen base policy" with the failure mode the benchmark is built around.

    It is the scripted expert with a *systematic* localisation bias (``bias`` x clearance, in a per-episode random
    direction, plus a yaw bias) and no jam recovery: it aligns to the wrong spot and pushes down. It reads
    privileged state through ``env``, so it is for tests and pipeline smoke runs, not a learned policy.
    """

    def __init__(self, env, bias: float = 2.0, yaw_bias: float = 0.5, seed: int = 0):
        self.env = env.unwrapped
        self.spec = self.env.spec_task
        self.bias, self.yaw_bias = bias, yaw_bias
        self.rng = np.random.default_rng(seed)
        self.expert: ScriptedExpert | None = None

    def reset(self) -> None:
        spec = self.spec
        params = ExpertParams(perception_xy=0.0, perception_yaw=0.0, max_recoveries=0)
        self.expert = ScriptedExpert(spec, seed=int(self.rng.integers(2**31)), params=params)
        state = self.env.privileged_state()
        self.expert.reset(state)
        ang = self.rng.uniform(0, 2 * np.pi)
        b = self.bias * spec.clearance * np.array([np.cos(ang), np.sin(ang)])
        yb = self.yaw_bias * spec.yaw_limit * self.rng.choice([-1.0, 1.0])
        self.expert.estimate = self.expert.estimate + np.array([b[0], b[1], yb])
        self.expert.phase = "approach" if state["insertion_depth"] < 0 else self.expert.phase

    def act(self, obs: dict, task: str) -> np.ndarray:
        return self.expert.act(self.env.privileged_state())


def cli_overrides(overrides: dict) -> list[str]:
    """`{"guidance.weight": 0.5, "guidance.max_norm": None}` → `["--guidance.weight=0.5", "--guidance.max_norm=null"]`,
    the form LeRobot's `PreTrainedConfig.from_pretrained(..., cli_overrides=...)` parses. An old flat guidance
    name is refused, naming its new one."""
    def text(value) -> str:
        if value is None:
            return "null"
        if isinstance(value, bool):
            return str(value).lower()
        return str(value)

    args = [f"--{name}={text(value)}" for name, value in overrides.items()]
    if (error := renamed_flags_error(args, prefix="--")) is not None:
        raise ValueError(error)
    return args


class LeRobotPolicyAdapter:
    """A frozen LeRobot policy, run exactly as ``lerobot-eval``'s rollout runs it, on a single (unbatched) env.

    ``make_policy(cfg, env_cfg=...)`` + ``make_pre_post_processors(...)`` with the device override, the env's
    ``get_env_processors()``, ``preprocess_observation`` + ``task``, ``select_action`` under ``inference_mode``.
    ``overrides`` are policy config fields set as ``lerobot-eval --policy.<name>=<value>`` sets them (e.g.
    ``{"guidance.weight": 0.5}``), so the config is validated with them before the policy is built. ``wrap``, when
    given, is called on the loaded policy and its result is what runs: an experiment changes a deployed policy
    there without a config field (e.g. Table IV's controls, ``lerobot_prefflow.experiments.controls``). It must keep
    ``select_action``, ``predict_action_chunk``, ``reset``, ``eval`` and ``config``.
    """

    def __init__(self, policy_path: str | Path, env_cfg, device: str = "cpu", overrides: dict | None = None,
                 wrap: Callable | None = None):
        import torch  # noqa: F401
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.envs import make_env_pre_post_processors
        from lerobot.policies import make_policy, make_pre_post_processors
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
        # The checkpoint type's own loader (prefflow's migrates an older config.json's removed fields).
        config_json = Path(policy_path) / "config.json"
        policy_type = json.loads(config_json.read_text()).get("type") if config_json.is_file() else None
        loader = PreTrainedConfig.get_choice_class(policy_type) if policy_type else PreTrainedConfig
        cfg = loader.from_pretrained(str(policy_path), cli_overrides=cli_overrides(overrides or {}))
        cfg.pretrained_path = Path(policy_path)
        cfg.device = device
        self.cfg = cfg
        self.policy = make_policy(cfg=cfg, env_cfg=env_cfg)
        if wrap is not None:
            self.policy = wrap(self.policy)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=cfg,
            pretrained_path=cfg.pretrained_path,
            preprocessor_overrides={
                "device_processor": {"device": str(self.policy.config.device)},
                "rename_observations_processor": {"rename_map": {}},
            },
        )
        self.env_preprocessor, self.env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=cfg)

    def reset(self) -> None:
        self.policy.reset()

    def seed(self, seed: int) -> None:
        """Seed the flow noise from the episode seed, so that a rerun of an episode is identical."""
        import torch

        torch.manual_seed(seed)

    def _policy_batch(self, observations: Sequence[dict], task: str) -> dict:
        """Env observations stacked into one batch and run through the env's and the policy's preprocessors."""
        from lerobot.envs import preprocess_observation

        batch = {"agent_pos": np.stack([np.asarray(o["agent_pos"]) for o in observations])}
        pixels = observations[0].get("pixels")
        if isinstance(pixels, dict):
            batch["pixels"] = {k: np.stack([np.asarray(o["pixels"][k]) for o in observations]) for k in pixels}
        elif pixels is not None:  # one camera as one array (Meta-World): LeRobot names it `observation.image`
            batch["pixels"] = np.stack([np.asarray(o["pixels"]) for o in observations])
        observation = preprocess_observation(batch)
        observation["task"] = [task] * len(observations)
        return self.preprocessor(self.env_preprocessor(observation))

    def _env_action(self, action) -> np.ndarray:
        """A normalised (B, A) policy action → the (B, 4) env action, through both postprocessors."""
        from lerobot.utils.constants import ACTION

        action = self.env_postprocessor({ACTION: self.postprocessor(action)})[ACTION]
        return action.to("cpu").numpy().reshape(action.shape[0], -1)

    def act(self, obs: dict, task: str) -> np.ndarray:
        import torch

        observation = self._policy_batch([obs], task)
        with torch.inference_mode():
            action = self.policy.select_action(observation)
        return self._env_action(action)[0]

    def noise_shape(self) -> tuple[int, ...]:
        """Shape of one episode's initial flow noise per chunk, as the policy itself would draw it."""
        cfg = self.policy.config
        backbone = getattr(self.policy, "backbone", None)  # a policy over a frozen base (prefflow, qgf, flowdagger)
        if backbone is not None:
            # prefflow and the baselines built on it (qgf) may rerank several candidates per observation
            rerank = isinstance(cfg, PrefflowConfig) and cfg.inference_mode == "rerank"
            return (cfg.rerank_candidates if rerank else 1, backbone.chunk_size, backbone.padded_action_dim)
        return (1, cfg.chunk_size, cfg.max_action_dim)

    def act_chunks(self, observations: Sequence[dict], task: str, generators: Sequence) -> np.ndarray:
        """The next `n_action_steps` env actions of several episodes, in one batched policy call.

        Episode i's flow noise comes from `generators[i]`, drawn as `act` draws it from the global generator, so a
        batch reproduces one-at-a-time episodes up to floating-point batching effects. Returns (B, n_action_steps, 4).
        """
        import torch

        observation = self._policy_batch(observations, task)
        shape = self.noise_shape()
        # The same draw as lerobot.policies.common.flow_matching.sample_noise, from each episode's own generator.
        noise = torch.cat([torch.normal(0.0, 1.0, size=shape, generator=g, dtype=torch.float32)
                           for g in generators]).to(self.policy.config.device)
        with torch.inference_mode():
            chunk = self.policy.predict_action_chunk(observation, noise=noise)[:, : self.policy.config.n_action_steps]
        return np.stack([self._env_action(chunk[:, k]) for k in range(chunk.shape[1])], axis=1)


def env_config_for(task: str, split: str = "deploy", image_size: int = 64, episode_length: int | None = None):
    from lerobot_prefflow.sim.configuration import PrefFlowInsertionEnvConfig

    kw = {"task": task, "split": split, "image_size": image_size}
    if episode_length is not None:
        kw["episode_length"] = episode_length
    return PrefFlowInsertionEnvConfig(**kw)


# ----------------------------------------------------------------- recording
def summarize(stats: Sequence[EpisodeStats]) -> dict:
    n = len(stats)
    with_to = [s for s in stats if s.takeovers > 0]
    return {
        "episodes": n,
        "success_rate": float(np.mean([s.success for s in stats])) if n else 0.0,
        "episodes_with_takeover": len(with_to),
        "takeovers_per_episode": float(np.mean([s.takeovers for s in stats])) if n else 0.0,
        "takeover_seconds_per_episode": float(np.mean([s.takeover_seconds for s in stats])) if n else 0.0,
        "takeover_seconds_per_takeover_episode": (
            float(np.mean([s.takeover_seconds for s in with_to])) if with_to else 0.0
        ),
        "reasons": {r: sum(s.reasons.count(r) for s in stats) for r in ("misaligned", "jammed", "drift")},
    }


def record_takeovers(policy: Policy, task: str, n_episodes: int, root: str | Path, repo_id: str | None = None,
                     split: str = "deploy", seed_offset: int = 0, image_size: int = 64,
                     episode_length: int | None = None, gate_cfg: GateConfig | None = None,
                     overwrite: bool = False, progress: bool = True, require_takeover: bool = False,
                     env=None, videos_dir: str | Path | None = None) -> dict:
    """Record ``n_episodes`` takeover episodes (DAgger schema, ``record_autonomous=True``) at ``root``.

    Seeds come from the ``takeovers`` range. With ``require_takeover`` only episodes with at least one takeover
    are kept (up to 3 x n_episodes seeds are tried). Per-episode statistics are also written to
    ``<root>/meta/prefflow_takeovers.json``. ``policy`` is a :class:`Policy` (e.g. :class:`LeRobotPolicyAdapter`);
    pass ``env`` to reuse an env the policy is bound to (:class:`BiasedScriptedPolicy`).
    """
    from tqdm import tqdm

    from lerobot_prefflow.sim.recording import atomic_dataset, dataset_features, default_repo_id, make_env, \
        obs_to_frame, save_video, tile
    from lerobot_prefflow.sim.seeds import episode_seeds

    own_env = env is None
    env = env if env is not None else make_env(task, split, image_size, episode_length)
    seeds = episode_seeds("takeovers", n_episodes * (3 if require_takeover else 1), seed_offset)
    kept: list[EpisodeStats] = []
    skipped: list[int] = []
    try:
        with atomic_dataset(root, repo_id or default_repo_id("takeovers", task),
                            dataset_features(image_size, intervention=True), overwrite=overwrite) as ds:
            bar = tqdm(total=n_episodes, desc=f"takeovers {task}/{split}", disable=not progress, unit="ep")
            for seed in seeds:
                if len(kept) >= n_episodes:
                    break
                frames: list = []
                st = run_takeover_episode(env, policy, seed, gate_cfg,
                                          on_frame=lambda o, a, h, frames=frames: frames.append((o, a, h)))
                if require_takeover and st.takeovers == 0:
                    skipped.append(seed)
                    continue
                desc = env.unwrapped.task_description
                for o, a, h in frames:
                    ds.add_frame(obs_to_frame(o, a, desc, intervention=h))
                ds.save_episode()
                if videos_dir is not None:
                    save_video([tile(o["pixels"]) for o, _, _ in frames],
                               Path(videos_dir) / f"episode_{len(kept):03d}_seed{seed}.mp4")
                kept.append(st)
                bar.update(1)
                bar.set_postfix(takeovers=st.takeovers, to_s=f"{st.takeover_seconds:.1f}", ok=st.success)
            bar.close()
            if len(kept) < n_episodes:
                raise RuntimeError(
                    f"only {len(kept)} of {len(seeds)} episodes had a takeover; nothing was written. "
                    "Drop --require-takeover or record more episodes."
                )
            summary = {**summarize(kept), "task": task, "split": split, "gate": asdict(gate_cfg or GateConfig()),
                       "skipped_seeds_without_takeover": skipped, "per_episode": [asdict(s) for s in kept]}
            (Path(ds.root) / "meta" / "prefflow_takeovers.json").write_text(json.dumps(summary, indent=2))
    finally:
        if own_env:
            env.close()
    summary["root"] = str(Path(root).resolve())
    return summary


def evaluate(policy: Policy, task: str, n_episodes: int = 50, split: str = "deploy", purpose: str = "evaluation",
             seed_offset: int = 0, image_size: int = 64, episode_length: int | None = None,
             takeovers: bool = False, gate_cfg: GateConfig | None = None, env=None) -> dict:
    """Success rate of ``policy`` on ``n_episodes`` seeds of ``purpose`` (no recording).

    With ``takeovers=True`` the gate and expert are active (useful to measure takeover statistics only).
    """
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    own_env = env is None
    env = env if env is not None else make_env(task, split, image_size, episode_length)
    gate = gate_cfg or GateConfig()
    if not takeovers:
        gate = GateConfig(**{**asdict(gate), "max_takeovers": 0})
    try:
        stats = [run_takeover_episode(env, policy, s, gate) for s in episode_seeds(purpose, n_episodes, seed_offset)]
    finally:
        if own_env:
            env.close()
    return {**summarize(stats), "task": task, "split": split, "seeds": [s.seed for s in stats],
            "successes": [s.success for s in stats]}


def evaluate_expert(task: str, n_episodes: int = 50, split: str = "deploy", purpose: str = "evaluation",
                    seed_offset: int = 0) -> dict:
    """Scripted-expert success rate (state only, no rendering)."""
    from lerobot_prefflow.sim.expert import run_expert_episode
    from lerobot_prefflow.sim.recording import make_env
    from lerobot_prefflow.sim.seeds import episode_seeds

    env = make_env(task, split, observation_type="agent_pos")
    try:
        res = [run_expert_episode(env, s) for s in episode_seeds(purpose, n_episodes, seed_offset)]
    finally:
        env.close()
    return {"task": task, "split": split, "episodes": n_episodes,
            "success_rate": float(np.mean([r["success"] for r in res])),
            "mean_steps": float(np.mean([r["steps"] for r in res])),
            "recoveries": int(sum(r["recoveries"] for r in res)),
            "failed_seeds": [r["seed"] for r in res if not r["success"]]}
