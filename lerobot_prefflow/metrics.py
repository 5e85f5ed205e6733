"""How well a scorer ranks its pairs and how large its gradients are: one definition for training logs and cards.

`PairMetrics` accumulates sums over any number of batches; the policy's `forward` reports one batch with it
(lerobot-train's logs) and `PrefflowPolicy.validation_metrics` a whole dataset (the model card), so the two can
never disagree on what a metric means.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .losses import gradient_norm


class PairMetrics:
    """Running sums over pairs (both chunks) and anchors. All values in the base's normalised action space."""

    def __init__(self, grad_cap: float):
        self.grad_cap = grad_cap
        self.n_pairs = self.n_anchors = 0
        self._correct = self._margin = self._pair_norm = self._above = self._pair_max = 0.0
        self._anchor_norm = self._anchor_noisy_norm = 0.0
        self._n_clean = self._n_noisy = 0

    def add_pairs(self, preferred_scores: Tensor, rejected_scores: Tensor, preferred_grads: Tensor,
                  rejected_grads: Tensor) -> None:
        """Scores (N,) and gradients (N, K, A) of N pairs' preferred and rejected chunks."""
        norms = gradient_norm(torch.cat([preferred_grads.detach(), rejected_grads.detach()]))
        self._correct += float((preferred_scores > rejected_scores).sum())
        self._margin += float((preferred_scores - rejected_scores).sum())
        self._pair_norm += float(norms.sum())
        self._above += float((norms > self.grad_cap).sum())
        self._pair_max = max(self._pair_max, float(norms.max())) if norms.numel() else self._pair_max
        self.n_pairs += int(preferred_scores.shape[0])

    def add_anchors(self, grads: Tensor | None = None, noisy_grads: Tensor | None = None) -> None:
        """∇F at the expert's chunks a^E and/or at a^E + ε (the zero-gradient loss's inputs), (N, K, A) each."""
        if grads is not None:
            self._anchor_norm += float(gradient_norm(grads.detach()).sum())
            self._n_clean += int(grads.shape[0])
        if noisy_grads is not None:
            self._anchor_noisy_norm += float(gradient_norm(noisy_grads.detach()).sum())
            self._n_noisy += int(noisy_grads.shape[0])
        self.n_anchors += int((grads if grads is not None else noisy_grads).shape[0])

    def compute(self) -> dict:
        """The means (None where there was nothing to average) and the counts."""

        def mean(total: float, count: int) -> float | None:
            return total / count if count else None

        return {
            "pair_accuracy": mean(self._correct, self.n_pairs),
            "score_margin": mean(self._margin, self.n_pairs),
            "grad_norm_pairs": mean(self._pair_norm, 2 * self.n_pairs),
            "grad_norm_pairs_max": self._pair_max if self.n_pairs else None,
            "frac_above_cap": mean(self._above, 2 * self.n_pairs),
            "grad_norm_anchors": mean(self._anchor_norm, self._n_clean),
            "grad_norm_anchors_noisy": mean(self._anchor_noisy_norm, self._n_noisy),
            "n_pairs": self.n_pairs,
            "n_anchors": self.n_anchors,
        }
