"""A frozen LeRobot policy run as ``lerobot-eval`` runs it (:class:`LeRobotPolicyAdapter`), and what it is built from:
the insertion env's LeRobot config (:func:`env_config_for`) and ``--policy.*`` overrides (:func:`cli_overrides`)."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from lerobot_prefflow.guidance_config import renamed_flags_error
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig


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

