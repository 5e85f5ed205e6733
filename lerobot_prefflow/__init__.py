"""lerobot-prefflow: PreferenceFlow for LeRobot.

Guide a frozen pi05 flow policy at test time with a small preference scorer learned from human takeovers.
Importing this package registers with LeRobot:

- policy `prefflow` (a frozen pi05 + a trainable scorer) and its processors,
- policy `flowdagger` (the FlowDAgger baseline: a frozen base + a trainable noise-steering network),
- policy `qgf` (the QGF baseline: prefflow's scorer network trained as an outcome critic, guiding the same way),
- policy `prefflow_temporal` (the temporal-self-attention ablation of prefflow's scorer, for the benchmark),
- policy `pi05_small` (LeRobot's pi05 at laptop size, for tests and the simulated benchmark),
- policy `pi0_small` (LeRobot's pi0 with pi05_small's towers, for the pi0 backbone's tests),
- policy `smolvla_small` (LeRobot's SmolVLA on a small VLM built in code, no Hub download),
- processor step `prefflow_action_offset` (a fixed offset on every action: Table IV's constant correction as a
  postprocessor step, `policies/action_offset.py`),
- env `prefflow_insertion` (the simulated precision-insertion tasks; running it needs the `[sim]` extra),
- env `prefflow_metaworld` (LeRobot's Meta-World env at a small image size; needs the `[metaworld]` extra),
- robot `prefflow_sim` (that env as a LeRobot robot) and teleoperator `prefflow_scripted` (the scripted human),
  for lerobot-record / lerobot-rollout in simulation.

It stays light (configs and processors only): models load when a policy is built, MuJoCo when an env is made or
the simulated robot connects.
"""

from .policies.pi05_small import PI05SmallConfig
from .policies.pi05_small import processor_pi05_small as _pi05_small_processors  # noqa: F401  (registers steps)
from .policies.pi0_small import PI0SmallConfig
from .policies.smolvla_small import SmolVLASmallConfig
from .policies.smolvla_small import processor_smolvla_small as _smolvla_small_processors  # noqa: F401  (registers steps)
from .policies.prefflow import PrefflowConfig
from .policies.prefflow import processor_prefflow as _prefflow_processors  # noqa: F401  (registers steps)
from .policies import action_offset as _action_offset  # noqa: F401  (registers prefflow_action_offset)
from .policies.flowdagger import FlowDAggerConfig
from .policies.qgf import QGFConfig
from .policies.prefflow_temporal import PrefflowTemporalConfig
from .sim.lerobot_robot import config_robot as _sim_robot  # noqa: F401  (registers --robot.type=prefflow_sim)
from .sim.lerobot_robot import config_teleop as _sim_teleop  # noqa: F401  (registers --teleop.type=prefflow_scripted)
from .sim import configuration as _sim_configuration  # noqa: F401  (registers the env type; no MuJoCo import)
from .metaworld import configuration as _metaworld_configuration  # noqa: F401  (registers prefflow_metaworld)

__all__ = ["FlowDAggerConfig", "PI0SmallConfig", "PI05SmallConfig", "PrefflowConfig", "PrefflowTemporalConfig",
           "QGFConfig", "SmolVLASmallConfig", "load_scorer"]
__version__ = "0.1.0"


def __getattr__(name: str):
    # `from lerobot_prefflow import load_scorer`: loaded on first use, so that LeRobot's plugin discovery (which
    # imports this package in every lerobot-* command) does not import the policy's model code.
    if name == "load_scorer":
        from .policies.prefflow.loading import load_scorer

        return load_scorer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
