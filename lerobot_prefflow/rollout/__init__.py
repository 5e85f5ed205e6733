"""The rollout harness: policies driving the insertion env (:mod:`lerobot_prefflow.sim`), with or without the
scripted human taking over, evaluated or recorded as LeRobot datasets.

- :mod:`~lerobot_prefflow.rollout.policy`: a frozen LeRobot policy run as ``lerobot-eval`` runs it
  (``LeRobotPolicyAdapter``), ``env_config_for``, ``cli_overrides``;
- :mod:`~lerobot_prefflow.rollout.scripted_policy`: ``BiasedScriptedPolicy``, a stand-in base for tests;
- :mod:`~lerobot_prefflow.rollout.gate`: the takeover gate (``GateConfig``, ``TakeoverGate``) and the correcting
  expert's parameters;
- :mod:`~lerobot_prefflow.rollout.episodes`: the episode runners (``run_takeover_episode``, ``run_episode_wave``),
  ``EpisodeStats`` and ``summarize``;
- :mod:`~lerobot_prefflow.rollout.evaluation`: the evaluator (``evaluate``, ``evaluate_batched``,
  ``evaluate_expert``);
- :mod:`~lerobot_prefflow.rollout.recording`: the recorders (``record_demos``, ``record_takeovers``,
  ``expert_video``), on :mod:`~lerobot_prefflow.rollout.dataset` (the LeRobotDataset writer) and
  :mod:`~lerobot_prefflow.rollout.video` (mp4).

Until issue 32 these were ``lerobot_prefflow.sim.takeovers``, ``.evaluation`` and ``.recording``; those modules
still re-export every name.
"""
