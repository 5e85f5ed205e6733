"""Configuration of the `qgf` baseline: a QGF-style critic on a frozen LeRobot flow policy.

QGF guides a frozen flow policy with the gradient of a critic of trajectory outcomes. Here the critic is
prefflow's own scorer network F(s, a[0:K]), fitted by binary cross-entropy to the outcome rows (role 3) that
prefflow-bench writes from expert demos (label 1) and failed base rollouts (label 0), and deployed with exactly
prefflow's guided sampler. So every `PrefflowConfig` field keeps its meaning (the scorer, the guidance, the
sampling); only the Bradley–Terry and gradient-penalty fields (`temperature`, `grad_cap`, `lambda_*`,
`anchor_noise_std`) go unused, since the critic trains on outcomes, not pairs.
"""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from ..prefflow.configuration_prefflow import PrefflowConfig


@PreTrainedConfig.register_subclass("qgf")
@dataclass
class QGFConfig(PrefflowConfig):
    """`PrefflowConfig`'s fields (docs/flags.md), trained as an outcome critic (`lerobot-train --policy.type=qgf`
    on an outcome dataset, `lerobot_prefflow.experiments.datasets.outcome_dataset`)."""
