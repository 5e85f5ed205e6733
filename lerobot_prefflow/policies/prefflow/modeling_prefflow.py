"""`prefflow`: PreferenceFlow on a frozen LeRobot pi05.

The policy holds the frozen base outside its module tree (so its weights are never optimised, clipped, moved into
train mode or written into a checkpoint) and a small trainable `PreferenceScorer`. `forward` is the paper's
training objective on a pairs dataset (see `lerobot_prefflow.data.schema`); `predict_action_chunk` samples the base
with preference guidance, with reranking, or plainly.
"""

from __future__ import annotations

import builtins
import logging
from collections import deque
from pathlib import Path

import torch
from torch import Tensor

from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.pretrained import PreTrainedPolicy, T
from lerobot.utils.constants import ACTION

from ...backbone import PI05Backbone
from ...base import (
    BASE_WEIGHTS,
    BaseResolutionError,
    fingerprint_mismatch_message,
    fingerprint_weights,
    load_frozen_base,
    resolve_base,
)
from ...data.schema import (
    HUMAN_CHUNK,
    OUTCOME,
    ROBOT_CHUNK,
    ROLE,
    ROLE_ANCHOR,
    ROLE_OUTCOME,
    ROLE_PAIR,
    check_pairs_features,
)
from ...feature_cache import stop_decoding_videos
from ...hub import PrefflowHubMixin
from ...guidance import CompiledGuidance, GuidanceStats, rerank_chunks, sample_guided_chunk
from ...losses import (
    bradley_terry_loss,
    gradient_cap_loss,
    gradient_norm,
    noisy_anchor_actions,
    pair_accuracy,
    total_preference_loss,
    zero_gradient_loss,
)
from ...scorer import PreferenceScorer, score_and_gradient
from .configuration_prefflow import PrefflowConfig

logger = logging.getLogger(__name__)


def flipped_pairs(indices: Tensor, fraction: float, seed: int) -> Tensor:
    """Which pairs get their label reversed in the randomised-label control: a fixed hash of the dataset index,
    so the same pairs are flipped at every epoch and in every run with the same seed."""
    if fraction <= 0:
        return torch.zeros_like(indices, dtype=torch.bool)
    mixed = (indices.long() * 2654435761 + seed * 40503 + 12345) % (1 << 32)
    return mixed.double() / float(1 << 32) < fraction


class PrefflowPolicy(PrefflowHubMixin, PreTrainedPolicy):
    """A frozen pi05 guided by a preference scorer learned from human takeovers."""

    config_class = PrefflowConfig
    name = "prefflow"

    def __init__(self, config: PrefflowConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config

        # 1. The frozen base, verified and fingerprinted.
        resolved = resolve_base(config.base_path, config.base_revision)
        base = load_frozen_base(resolved, device=config.device)
        fingerprint = fingerprint_weights(resolved.path / BASE_WEIGHTS)
        if config.base_fingerprint is None:
            config.base_fingerprint = fingerprint
        elif config.base_fingerprint != fingerprint:
            message = fingerprint_mismatch_message(config.base_fingerprint, fingerprint, config.base_path,
                                                   config.base_revision)
            if not config.allow_base_mismatch:
                raise BaseResolutionError(message)
            logger.warning("%s Continuing because allow_base_mismatch=true.", message)
        object.__setattr__(self, "_frozen_base", base)  # not a submodule: no parameters, no state_dict entries
        self.backbone = PI05Backbone(base, config.feature_source)

        # 2. Shapes agree between the config, the base and the data.
        k, action_dim = config.scored_steps, self.backbone.action_dim
        if k > self.backbone.chunk_size:
            raise ValueError(
                f"prefflow: `scored_steps` (K={k}) is larger than the base's chunk ({self.backbone.chunk_size} steps). "
                f"Use K ≤ {self.backbone.chunk_size}."
            )
        if config.n_action_steps > self.backbone.chunk_size:
            raise ValueError(
                f"prefflow: `n_action_steps` ({config.n_action_steps}) exceeds the base's chunk "
                f"({self.backbone.chunk_size})."
            )
        if ACTION in config.output_features and config.output_features[ACTION].shape[0] != action_dim:
            raise ValueError(
                f"prefflow: the dataset's actions have {config.output_features[ACTION].shape[0]} dims but the base "
                f"acts in {action_dim}. Convert takeovers recorded on the base's robot (same action space)."
            )
        if dataset_meta is not None:
            check_pairs_features(dataset_meta.features, k, action_dim)

        # 3. The only trainable part.
        self.scorer = PreferenceScorer(
            conditioning_dim=self.backbone.conditioning_dim,
            action_dim=action_dim,
            num_steps=k,
            width=config.scorer_width,
            num_heads=config.scorer_heads,
            num_layers=config.scorer_layers,
            temporal_self_attention=config.temporal_self_attention,
            dropout=config.scorer_dropout,
        ).to(self.backbone.device)
        self.last_guidance_stats: GuidanceStats | None = None
        self._feature_cache = None
        if config.use_feature_cache and dataset_meta is not None:
            self._feature_cache = self._open_feature_cache(resolved, fingerprint, dataset_meta)
            if self._feature_cache.covers(dataset_meta):  # lerobot-train's dataset reads with this metadata
                skipped = stop_decoding_videos(dataset_meta)
                if skipped:
                    logger.info("prefflow: training frames are read without decoding %s (the cache replaces "
                                "them)", ", ".join(skipped))
        self.reset()

    def _open_feature_cache(self, resolved, fingerprint: str, dataset_meta):
        """Load (or build once) the conditioning cache of the training dataset; see feature_cache.py."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from ...feature_cache import build_cache, cache_key, default_cache_root
        from .processor_prefflow import make_prefflow_pre_post_processors

        cfg = self.config
        key = cache_key(fingerprint, resolved.path, cfg.feature_source, Path(dataset_meta.root),
                        cfg.feature_cache_dtype)
        directory = Path(cfg.feature_cache_dir or default_cache_root()) / key
        preprocessor, _ = make_prefflow_pre_post_processors(cfg)
        dataset = LeRobotDataset(dataset_meta.repo_id, root=dataset_meta.root)
        cache = build_cache(directory, self.backbone, preprocessor, dataset, dtype=cfg.feature_cache_dtype)
        logger.info("prefflow: conditioning cache %s (%d frames, %.1f KiB/frame)", directory, cache.meta["frames"],
                    cache.bytes_per_frame / 1024)
        return cache

    def conditioning(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Frozen conditioning tokens (B, P, D) and mask (B, P): from the cache when enabled, else one prefix pass."""
        if self._feature_cache is not None and "index" in batch:
            return self._feature_cache.lookup(batch["index"], self.backbone.device)
        with torch.no_grad():
            encoded = self.backbone.encode(batch)
        return encoded.tokens, encoded.mask

    # ----------------------------------------------------------------------------------------------------------
    @property
    def base(self) -> PreTrainedPolicy:
        return self._frozen_base

    def _apply(self, fn, recurse=True):
        # `.to(device)` must move the (unregistered) base too.
        super()._apply(fn, recurse)
        base = self.__dict__.get("_frozen_base")
        if base is not None:
            base._apply(fn, recurse)
        return self

    @classmethod
    def from_pretrained(cls: builtins.type[T], pretrained_name_or_path: str | Path, *, strict: bool = True,
                        **kwargs) -> T:
        """LeRobot's loader, strict by default: a scorer checkpoint must hold every scorer tensor."""
        return super().from_pretrained(pretrained_name_or_path, strict=strict, **kwargs)

    def get_optim_params(self) -> dict:
        return self.scorer.parameters()

    def reset(self):
        self._action_queue = deque(maxlen=self.config.n_action_steps)

    # ----------------------------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """The PreferenceFlow objective on a batch of pairs and anchors (paper Eq. "total-pref-loss")."""
        if reduction != "mean":
            raise ValueError("prefflow computes pairwise losses; per-sample weighting (`--sample_weighting`) is "
                             "not supported. Leave it unset.")
        missing = [key for key in (HUMAN_CHUNK, ROBOT_CHUNK, ROLE) if key not in batch]
        if missing:
            raise KeyError(f"prefflow: the batch has no {missing}; train on a dataset made by `prefflow-pairs`.")
        cfg, k = self.config, self.config.scored_steps
        tokens, token_mask = self.conditioning(batch)
        context = self.scorer.project_context(tokens)
        if cfg.objective == "outcome":
            return self._outcome_loss(batch, context, token_mask)
        role = batch[ROLE].reshape(-1)
        pairs, anchors = role == ROLE_PAIR, role == ROLE_ANCHOR
        human = batch[HUMAN_CHUNK][:, :k].float()
        robot = batch[ROBOT_CHUNK][:, :k].float()
        zero = context.sum() * 0.0  # keeps empty terms on the graph
        logs: dict[str, float] = {"n_pairs": float(pairs.sum()), "n_anchors": float(anchors.sum())}

        pref_loss = cap_loss = zero_loss = zero
        if pairs.any():
            flip = flipped_pairs(batch["index"].reshape(-1), cfg.label_flip_fraction, cfg.label_flip_seed) \
                if cfg.label_flip_fraction > 0 else torch.zeros_like(pairs)
            flip = flip[pairs].to(human.device)[:, None, None]
            h, r = human[pairs], robot[pairs]
            preferred, rejected = torch.where(flip, r, h), torch.where(flip, h, r)
            ctx, mask = context[pairs], token_mask[pairs]
            scores, grads = score_and_gradient(
                self.scorer, torch.cat([ctx, ctx]), torch.cat([mask, mask]), torch.cat([preferred, rejected]),
                create_graph=True,
            )
            s_pref, s_rej = scores.chunk(2)
            g_pref, g_rej = grads.chunk(2)
            pref_loss = bradley_terry_loss(s_pref, s_rej, cfg.temperature)
            cap_loss = gradient_cap_loss(g_pref, g_rej, cfg.grad_cap)
            with torch.no_grad():
                norms = gradient_norm(grads)
                logs.update(
                    pair_accuracy=pair_accuracy(s_pref, s_rej).item(),
                    score_margin=(s_pref - s_rej).mean().item(),
                    grad_norm_pairs=norms.mean().item(),
                    grad_norm_pairs_max=norms.max().item(),
                    frac_above_cap=(norms > cfg.grad_cap).float().mean().item(),
                )
        if anchors.any() and cfg.lambda_zero > 0:
            noisy = noisy_anchor_actions(human[anchors], cfg.anchor_noise_std)
            _, g_anchor = score_and_gradient(self.scorer, context[anchors], token_mask[anchors], noisy,
                                             create_graph=True)
            zero_loss = zero_gradient_loss(g_anchor)
            logs["grad_norm_anchors"] = gradient_norm(g_anchor).mean().item()

        loss = total_preference_loss(pref_loss, cap_loss, zero_loss, cfg.lambda_cap, cfg.lambda_zero)
        logs.update(loss=loss.item(), loss_pref=pref_loss.item(), loss_cap=cap_loss.item(),
                    loss_zero=zero_loss.item())
        return loss, logs

    def _outcome_loss(self, batch: dict[str, Tensor], context: Tensor, mask: Tensor) -> tuple[Tensor, dict]:
        """QGF baseline: F(s, a) as the logit of success, fitted to binary trajectory outcomes."""
        rows = batch[ROLE].reshape(-1) == ROLE_OUTCOME
        if OUTCOME not in batch or not rows.any():
            raise KeyError("prefflow objective=outcome needs rows with role 3 and an `observation.prefflow.outcome` "
                           "label (the QGF critic dataset of prefflow-bench).")
        labels = batch[OUTCOME].reshape(-1)[rows].float()
        actions = batch[HUMAN_CHUNK][rows][:, : self.config.scored_steps].float()
        logits = self.scorer(context[rows], mask[rows], actions)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels)
        with torch.no_grad():
            accuracy = ((logits > 0).float() == labels).float().mean().item()
        return loss, {"loss": loss.item(), "outcome_accuracy": accuracy, "n_outcome": float(rows.sum())}

    # ----------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """A chunk (B, H, A) in normalised action coordinates, per `inference_mode`.

        `noise` (B, H, padded A) fixes the initial sample; with the same noise and `guidance_weight=0` the result is
        bit-identical to the base's `predict_action_chunk`.
        """
        self.eval()
        cfg = self.config
        steps = cfg.num_inference_steps or self.backbone.num_inference_steps
        encoded = self.backbone.encode(batch)
        if cfg.inference_mode == "rerank":
            chunk, _ = rerank_chunks(self.backbone, encoded, self.scorer, cfg.rerank_candidates, cfg.scored_steps,
                                     noise=noise, num_steps=steps)
        elif cfg.inference_mode == "base":
            if noise is None:
                noise = self.backbone.sample_noise(encoded.batch_size, encoded.tokens.device)
            chunk = euler_integrate(lambda x_t, t: self.backbone.velocity(encoded, x_t, t), noise, steps)
        else:
            self.last_guidance_stats = GuidanceStats()
            chunk = sample_guided_chunk(
                self.backbone, encoded, self.scorer, cfg.guidance_weight, cfg.scored_steps, noise=noise,
                num_steps=steps, max_guidance_norm=cfg.max_guidance_norm, stats=self.last_guidance_stats,
                compiled=self._compiled_guidance(),
            )
            if self.last_guidance_stats.non_finite_steps:
                logger.warning("prefflow: %d flow steps had a non-finite ∇F and were left unguided.",
                               self.last_guidance_stats.non_finite_steps)
        return chunk[:, :, : self.backbone.action_dim]

    def _compiled_guidance(self) -> CompiledGuidance | None:
        """The compiled guidance step when `compile_guidance` is on (built once: compiled code is cached per input
        shape)."""
        if not self.config.compile_guidance:
            return None
        if getattr(self, "_compiled_step", None) is None:
            self._compiled_step = CompiledGuidance(self.scorer)
        return self._compiled_step

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Execute `n_action_steps` of each chunk, then replan from a new observation."""
        self.eval()
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()
