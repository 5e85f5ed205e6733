"""`qgf`: the QGF baseline, an outcome critic guiding a frozen flow policy.

The network, the frozen base and the deployment are `PrefflowPolicy`'s, so QGF and PreferenceFlow differ only in
what trains F: here `forward` fits F(s, a) as the logit of success to binary trajectory outcomes (rows with role
3 and an `observation.prefflow.outcome` label), where prefflow fits it to human-versus-robot pairs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ...data.schema import HUMAN_CHUNK, OUTCOME, ROBOT_CHUNK, ROLE, ROLE_OUTCOME
from ..prefflow.modeling_prefflow import PrefflowPolicy
from .configuration_qgf import QGFConfig


class QGFPolicy(PrefflowPolicy):
    """A frozen flow-matching base guided by the gradient of an outcome critic (QGF)."""

    config_class = QGFConfig
    name = "qgf"

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Binary cross-entropy of F(s, a[0:K]) (a logit) against each outcome row's success label."""
        if reduction != "mean":
            raise ValueError("qgf: per-sample weighting (`--sample_weighting`) is not supported. Leave it unset.")
        missing = [key for key in (HUMAN_CHUNK, ROBOT_CHUNK, ROLE) if key not in batch]
        if missing:
            raise KeyError(f"qgf: the batch has no {missing}; train on an outcome dataset in the pairs schema "
                           "(lerobot_prefflow.experiments.datasets.outcome_dataset).")
        tokens, token_mask = self.conditioning(batch)
        context = self.scorer.project_context(tokens)
        rows = batch[ROLE].reshape(-1) == ROLE_OUTCOME
        if OUTCOME not in batch or not rows.any():
            raise KeyError("qgf needs rows with role 3 and an `observation.prefflow.outcome` label (the QGF critic "
                           "dataset of prefflow-bench).")
        labels = batch[OUTCOME].reshape(-1)[rows].float()
        actions = batch[HUMAN_CHUNK][rows][:, : self.config.scored_steps].float()
        logits = self.scorer(context[rows], token_mask[rows], actions)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels)
        with torch.no_grad():
            accuracy = ((logits > 0).float() == labels).float().mean().item()
        return loss, {"loss": loss.item(), "outcome_accuracy": accuracy, "n_outcome": float(rows.sum())}
