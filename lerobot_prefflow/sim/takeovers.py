"""Moved (issue 32): the rollout harness that was here now lives in :mod:`lerobot_prefflow.rollout`, split by job:

- ``GateConfig``, ``TakeoverGate``, ``CORRECTION_EXPERT_PARAMS``: :mod:`lerobot_prefflow.rollout.gate`;
- ``Policy``, ``EpisodeStats``, ``run_takeover_episode``, ``summarize``: :mod:`lerobot_prefflow.rollout.episodes`;
- ``LeRobotPolicyAdapter``, ``env_config_for``, ``cli_overrides``: :mod:`lerobot_prefflow.rollout.policy`;
- ``BiasedScriptedPolicy``: :mod:`lerobot_prefflow.rollout.scripted_policy`;
- ``record_takeovers``: :mod:`lerobot_prefflow.rollout.recording`;
- ``evaluate``, ``evaluate_expert``: :mod:`lerobot_prefflow.rollout.evaluation`.

This module only re-exports them, so that imports, configs and scripts naming ``lerobot_prefflow.sim.takeovers``
keep working.
"""

from __future__ import annotations

from lerobot_prefflow.rollout.episodes import EpisodeStats, Policy, run_takeover_episode, summarize  # noqa: F401
from lerobot_prefflow.rollout.evaluation import evaluate, evaluate_expert  # noqa: F401
from lerobot_prefflow.rollout.gate import CORRECTION_EXPERT_PARAMS, GateConfig, TakeoverGate  # noqa: F401
from lerobot_prefflow.rollout.policy import LeRobotPolicyAdapter, cli_overrides, env_config_for  # noqa: F401
from lerobot_prefflow.rollout.recording import record_takeovers  # noqa: F401
from lerobot_prefflow.rollout.scripted_policy import BiasedScriptedPolicy  # noqa: F401
