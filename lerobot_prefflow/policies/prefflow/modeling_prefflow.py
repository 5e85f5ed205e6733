"""`prefflow`: PreferenceFlow on a frozen LeRobot flow policy (pi05, pi0 or SmolVLA; `backbones/registry.py`).

The policy holds the frozen base outside its module tree (so its weights are never optimised, clipped, moved into
train mode or written into a checkpoint) and a small trainable `PreferenceScorer`. `forward` is the paper's
training objective on a pairs dataset (see `lerobot_prefflow.data.schema`); `predict_action_chunk` samples the base
with preference guidance, with reranking, or plainly.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from lerobot.policies.chunk import ChunkPolicySpec, ExecutionMode
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.modeling_rtc import RTCProcessor

from ...data.schema import (
    HUMAN_CHUNK,
    ROBOT_CHUNK,
    ROLE,
    ROLE_ANCHOR,
    ROLE_PAIR,
)
from ...feature_cache import stop_decoding_videos
from ...guidance import (
    CompiledGuidance,
    Guidance,
    GuidanceStats,
    RTCInputs,
    executed_offset,
    rerank_chunks,
    sample_chunk,
    sample_guided_chunk,
)
from ...losses import (
    bradley_terry_loss,
    gradient_cap_loss,
    cross_state_loss,
    noisy_anchor_actions,
    other_episode_partner,
    total_preference_loss,
    zero_gradient_loss,
)
from ...metrics import PairMetrics
from ...scorer import PreferenceScorer
from ...scoring import score_and_gradient
from .configuration_prefflow import PrefflowConfig
from ..frozen_base import FrozenBaseMixin
from .hub_mixin import PrefflowHubMixin

logger = logging.getLogger(__name__)


@dataclass
class ScoredBatch:
    """F and ∇ₐF of one batch of pairs and anchors (`PrefflowPolicy.score_batch`); None where a part is absent."""

    zero: Tensor  # 0, on the scorer's graph: the value of an empty loss term
    preferred_scores: Tensor | None = None  # (N,) pairs
    rejected_scores: Tensor | None = None
    preferred_grads: Tensor | None = None  # (N, K, A)
    rejected_grads: Tensor | None = None
    anchor_grads: Tensor | None = None  # (M, K, A) at the expert's chunks a^E
    noisy_anchor_grads: Tensor | None = None  # at a^E + ε, what the zero-gradient loss penalises
    own_scores: Tensor | None = None  # (P,) F(s_i, h_i) for the pairs that have a cross-state partner
    other_scores: Tensor | None = None  # (P,) F(s_i, h_j), h_j a pair's human chunk from another episode


class PrefflowPolicy(PrefflowHubMixin, FrozenBaseMixin, PreTrainedPolicy):
    """A frozen flow-matching base (pi05, pi0, SmolVLA) guided by a preference scorer learned from human takeovers."""

    config_class = PrefflowConfig
    name = "prefflow"

    def __init__(self, config: PrefflowConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config

        # 1. The frozen base, fingerprinted (a scorer on another base is refused before its weights load), verified.
        resolved, fingerprint = self.attach_frozen_base(config, "scorer")

        # 2. Shapes agree between the config, the base and the data.
        k, action_dim = config.scored_steps, self.backbone.action_dim
        self.check_base_shapes(config, dataset_meta)
        if config.num_inference_steps is None:  # else PrefflowConfig checked the schedule against it
            try:
                config.guidance.schedule_spec().check(self.backbone.num_inference_steps)
            except ValueError as err:
                raise ValueError(f"prefflow: {err} (the base samples with {self.backbone.num_inference_steps} "
                                 "steps)") from err
        dims = config.guidance.dims
        if dims is not None and max(dims) >= action_dim:
            raise ValueError(f"prefflow: `guidance.dims` {dims} names dims the base does not have: its actions have "
                             f"{action_dim} dims (0 … {action_dim - 1}).")

        # 3. The only trainable part.
        self.scorer = PreferenceScorer(
            conditioning_dim=self.backbone.conditioning_dim,
            action_dim=action_dim,
            scored_steps=k,
            width=config.scorer_width,
            num_heads=config.scorer_heads,
            num_layers=config.scorer_layers,
            temporal_self_attention=config.temporal_self_attention,
            dropout=config.scorer_dropout,
        ).to(self.backbone.device)
        self.last_guidance_stats: GuidanceStats | None = None  # the latest guided chunk's
        self._guidance_log: list[GuidanceStats] | None = None
        self._feature_cache = None
        self._offsets_warned: set[int] = set()
        # What guidance's scorer reads of an encoded observation: None, the observation itself. A callable
        # (EncodedObservation → EncodedObservation) changes that without a config field, e.g. the shuffled-context
        # control (lerobot_prefflow/experiments/controls.py).
        self.scorer_view = None
        self.init_rtc_processor()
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
    def get_optim_params(self) -> dict:
        return self.scorer.parameters()

    def reset(self):
        self._action_queue = deque(maxlen=self.config.n_action_steps)
        self.non_finite_steps_this_episode = 0  # (sample, flow step) pairs left unguided since the last reset
        self._warned_non_finite = False

    # ---------------------------------------------------------------------------------- real-time chunking
    def supports_rtc(self) -> bool:
        return True

    def chunk_inference_spec(self) -> ChunkPolicySpec:
        """What LeRobot 0.7's chunk runner (lerobot-rollout's async inference, lerobot-policy-server) plans with:
        the frozen base's horizon, since `PrefflowConfig` has no `chunk_size` of its own; RTC guided, not trained."""
        return ChunkPolicySpec(prediction_steps=self.backbone.chunk_size, execution_steps=self.config.n_action_steps,
                               modes=(ExecutionMode.CHUNK, ExecutionMode.RTC_GUIDED), training_max_delay=0)

    def init_rtc_processor(self) -> None:
        """Build the RTC processor from `config.rtc_config` (as `PI05Policy.init_rtc_processor`); lerobot-rollout
        calls it after setting the config for `--inference.type=rtc`."""
        self.rtc_processor = RTCProcessor(self.config.rtc_config) if self.config.rtc_config is not None else None

    def _rtc_enabled(self) -> bool:
        return self.config.rtc_config is not None and self.config.rtc_config.enabled

    def _scored_offset(self, inference_delay: int | None) -> int:
        """Where the guided window starts: the first action that will be executed (see guidance.py)."""
        offset = executed_offset(inference_delay if self._rtc_enabled() else None, self.backbone.chunk_size,
                                 self.config.scored_steps)
        scores = self.config.inference_mode == "rerank" or self.config.guidance.weight != 0.0
        if scores and offset != self.config.scored_offset and offset not in self._offsets_warned:
            self._offsets_warned.add(offset)
            logger.warning(
                "prefflow: guiding chunk steps [%d, %d) (RTC inference_delay %s), but the scorer was trained on "
                "steps [%d, %d) (scored_offset). If the delay is typical, convert the takeovers again with "
                "`prefflow-pairs --scored_offset=%d` and retrain.", offset, offset + self.config.scored_steps,
                inference_delay, self.config.scored_offset, self.config.scored_offset + self.config.scored_steps,
                offset)
        return offset

    # ----------------------------------------------------------------------------------------------------------
    def score_batch(self, batch: dict[str, Tensor], *, create_graph: bool, use_cache: bool,
                    clean_anchors: bool = False, noisy_anchors: bool = True,
                    generator: torch.Generator | None = None) -> ScoredBatch:
        """F and ∇ₐF on a preprocessed batch of pairs (role 1) and anchors (role 2), as the objective sees them.

        Pairs are scored in one call (preferred chunks = human, then rejected = robot). Anchors get ∇F at a^E (`clean_anchors`) and/or at a^E + ε,
        ε ~ N(0, σ_a²) drawn from `generator` (`noisy_anchors`). `create_graph` keeps the gradients differentiable
        w.r.t. the scorer (training); `use_cache` reads the conditioning from the feature cache when there is one.
        """
        cfg, k = self.config, self.config.scored_steps
        if use_cache:
            tokens, token_mask = self.conditioning(batch)
        else:
            with torch.no_grad():
                encoded = self.backbone.encode(batch)
            tokens, token_mask = encoded.tokens, encoded.mask
        context = self.scorer.project_context(tokens)
        role = batch[ROLE].reshape(-1)
        pairs, anchors = role == ROLE_PAIR, role == ROLE_ANCHOR
        human = batch[HUMAN_CHUNK][:, :k].float()
        robot = batch[ROBOT_CHUNK][:, :k].float()
        scored = ScoredBatch(zero=context.sum() * 0.0)  # keeps empty loss terms on the graph
        if pairs.any():
            h, r = human[pairs], robot[pairs]
            preferred, rejected = h, r
            ctx, mask = context[pairs], token_mask[pairs]
            scores, grads = score_and_gradient(
                self.scorer, torch.cat([ctx, ctx]), torch.cat([mask, mask]), torch.cat([preferred, rejected]),
                create_graph=create_graph,
            )
            scored.preferred_scores, scored.rejected_scores = scores.chunk(2)
            scored.preferred_grads, scored.rejected_grads = grads.chunk(2)
            if cfg.lambda_cross_state > 0:
                # one pairs-dataset episode per takeover episode; the preprocessor keeps `episode_index` only
                if "episode_index" not in batch:
                    raise KeyError("prefflow: lambda_cross_state > 0 needs the batch's `episode_index`; train with "
                                   "lerobot-train on a `prefflow-pairs` dataset.")
                partner, found = other_episode_partner(batch["episode_index"].reshape(-1)[pairs].to(h.device))
                if found.any():
                    other, _ = score_and_gradient(self.scorer, ctx[found], mask[found], h[partner[found]],
                                                  create_graph=create_graph)
                    scored.own_scores = scored.preferred_scores[found]  # F(s, h)
                    scored.other_scores = other
        if anchors.any():
            ctx, mask, expert = context[anchors], token_mask[anchors], human[anchors]
            if clean_anchors:
                _, scored.anchor_grads = score_and_gradient(self.scorer, ctx, mask, expert, create_graph=create_graph)
            if noisy_anchors:
                noisy = noisy_anchor_actions(expert.cpu() if generator is not None else expert, cfg.anchor_noise_std,
                                             generator).to(expert.device)
                _, scored.noisy_anchor_grads = score_and_gradient(self.scorer, ctx, mask, noisy,
                                                                  create_graph=create_graph)
        return scored

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """The PreferenceFlow objective on a batch of pairs and anchors (paper Eq. "total-pref-loss")."""
        if reduction != "mean":
            raise ValueError("prefflow computes pairwise losses; per-sample weighting (`--sample_weighting`) is "
                             "not supported. Leave it unset.")
        missing = [key for key in (HUMAN_CHUNK, ROBOT_CHUNK, ROLE) if key not in batch]
        if missing:
            raise KeyError(f"prefflow: the batch has no {missing}; train on a dataset made by `prefflow-pairs`.")
        cfg = self.config
        scored = self.score_batch(batch, create_graph=True, use_cache=True,
                                  noisy_anchors=cfg.lambda_zero > 0)
        pref_loss = cap_loss = zero_loss = scored.zero
        metrics = PairMetrics(cfg.grad_cap)
        if scored.preferred_scores is not None:
            pref_loss = bradley_terry_loss(scored.preferred_scores, scored.rejected_scores, cfg.temperature)
            cap_loss = gradient_cap_loss(scored.preferred_grads, scored.rejected_grads, cfg.grad_cap)
            metrics.add_pairs(scored.preferred_scores.detach(), scored.rejected_scores.detach(),
                              scored.preferred_grads, scored.rejected_grads)
        if scored.noisy_anchor_grads is not None:
            zero_loss = zero_gradient_loss(scored.noisy_anchor_grads)
            metrics.add_anchors(noisy_grads=scored.noisy_anchor_grads)
        loss = total_preference_loss(pref_loss, cap_loss, zero_loss, cfg.lambda_cap, cfg.lambda_zero)
        cross_loss = scored.zero if scored.own_scores is None else \
            cross_state_loss(scored.own_scores, scored.other_scores, cfg.temperature)
        loss = loss + cfg.lambda_cross_state * cross_loss
        role = batch[ROLE].reshape(-1)
        logs: dict[str, float] = {"n_pairs": float((role == ROLE_PAIR).sum()),
                                  "n_anchors": float((role == ROLE_ANCHOR).sum())}
        logs.update({key: value for key, value in metrics.compute().items()
                     if value is not None and not key.startswith("n_")})
        logs.update(loss=loss.item(), loss_pref=pref_loss.item(), loss_cap=cap_loss.item(),
                    loss_zero=zero_loss.item())
        if cfg.lambda_cross_state > 0:
            logs["loss_cross"] = cross_loss.item()
        return loss, logs

    def validation_metrics(self, preprocessor, dataset, *, max_frames: int | None = 512, batch_size: int = 16,
                           anchor_noise_seed: int = 0) -> dict:
        """`PairMetrics` of this scorer on a pairs dataset (the model card's numbers), with the true labels.

        `max_frames` frames evenly spread over the dataset (all when None), each encoded by the base (never the
        training cache); anchors at a^E and at a^E + ε from a generator seeded `anchor_noise_seed`. Returns plain
        floats and counts: pair_accuracy, score_margin, grad_norm_pairs (both chunks of each pair),
        grad_norm_pairs_max, frac_above_cap, grad_norm_anchors, grad_norm_anchors_noisy, n_pairs, n_anchors,
        n_frames.
        """
        n = len(dataset)
        indices = list(range(n))
        if max_frames is not None and n > max_frames:
            indices = sorted({round(i * (n - 1) / (max_frames - 1)) for i in range(max_frames)})
        loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, indices), batch_size=batch_size,
                                             shuffle=False, num_workers=0)
        generator = torch.Generator().manual_seed(anchor_noise_seed)
        metrics = PairMetrics(self.config.grad_cap)
        was_training = self.training
        self.eval()
        try:
            for raw in loader:
                with torch.enable_grad(), torch.inference_mode(False):
                    scored = self.score_batch(preprocessor(raw), create_graph=False,
                                              use_cache=False, clean_anchors=True, generator=generator)
                if scored.preferred_scores is not None:
                    metrics.add_pairs(scored.preferred_scores.detach(), scored.rejected_scores.detach(),
                                      scored.preferred_grads, scored.rejected_grads)
                if scored.anchor_grads is not None:
                    metrics.add_anchors(scored.anchor_grads, scored.noisy_anchor_grads)
        finally:
            self.train(was_training)
        return {**metrics.compute(), "n_frames": len(indices)}

    # ----------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                             inference_delay: int | None = None, prev_chunk_left_over: Tensor | None = None,
                             execution_horizon: int | None = None, **kwargs) -> Tensor:
        """A chunk (B, H, A) in normalised action coordinates, per `inference_mode`.

        `noise` (B, H, padded A) fixes the initial sample; with the same noise and `guidance.weight=0` the result is
        bit-identical to the base's `predict_action_chunk`, with or without RTC. The RTC arguments are those
        `lerobot-rollout --inference.type=rtc` passes (`inference_delay`, `prev_chunk_left_over`: the previous
        chunk's unexecuted normalised actions); they act only when `config.rtc_config` is enabled, and go to
        LeRobot's `euler_integrate` exactly as pi05 passes them. RTC then corrects the guided velocity, and the
        scored window starts at `inference_delay` (guidance.py, "Real-time chunking").
        """
        self.eval()
        cfg = self.config
        steps = cfg.num_inference_steps or self.backbone.num_inference_steps
        rtc = RTCInputs(self.rtc_processor, self._rtc_enabled(), inference_delay, prev_chunk_left_over,
                        execution_horizon)
        offset = self._scored_offset(inference_delay) if cfg.inference_mode != "base" else 0
        encoded = self.backbone.encode(batch)
        if cfg.inference_mode == "rerank":
            chunk, _ = rerank_chunks(self.backbone, encoded, self.scorer, cfg.rerank_candidates, cfg.scored_steps,
                                     noise=noise, num_steps=steps, rtc=rtc, offset=offset)
        elif cfg.inference_mode == "base":  # the base's own sampler: no correction
            chunk = sample_chunk(self.backbone, encoded, noise=noise, num_steps=steps, rtc=rtc)
        else:
            self.last_guidance_stats = GuidanceStats()
            chunk = sample_guided_chunk(self.backbone, encoded, self.scorer, self.guidance(), noise=noise,
                                        num_steps=steps, stats=self.last_guidance_stats,
                                        compiled=self._compiled_guidance(), rtc=rtc, offset=offset,
                                        scorer_encoded=None if self.scorer_view is None
                                        else self.scorer_view(encoded))
            if self._guidance_log is not None:
                self._guidance_log.append(self.last_guidance_stats)
            self.non_finite_steps_this_episode += self.last_guidance_stats.non_finite_steps
            if self.last_guidance_stats.non_finite_steps and not self._warned_non_finite:
                self._warned_non_finite = True  # once per episode (reset); the count goes on
                logger.warning("prefflow: %d flow steps had a non-finite ∇F and followed the base's own velocity; "
                               "warned once per episode, counted in `non_finite_steps_this_episode`.",
                               self.last_guidance_stats.non_finite_steps)
        return chunk[:, :, : self.backbone.action_dim]

    def guidance(self) -> Guidance:
        """How `predict_action_chunk` guides, from `config.guidance` (a `GuidanceConfig`) and K."""
        g = self.config.guidance
        return Guidance(weight=g.weight, scored_steps=self.config.scored_steps, schedule=g.schedule_spec(),
                        max_norm=g.max_norm, normalize=g.normalize,
                        dims=tuple(g.dims) if g.dims is not None else None,
                        through_velocity=g.gradient == "through_velocity")

    def record_guidance_stats(self) -> list[GuidanceStats]:
        """From now on keep every guided chunk's `GuidanceStats` (‖∇F‖ per flow step, non-finite and capped steps)
        in the returned list, e.g. to plot ‖∇F‖ over a whole evaluation."""
        self._guidance_log = []
        return self._guidance_log

    def _compiled_guidance(self) -> CompiledGuidance | None:
        """The compiled guidance step when `guidance.compile` is on (built once: compiled code is cached per input
        shape)."""
        if not self.config.guidance.compile:
            return None
        if getattr(self, "_compiled_step", None) is None:
            self._compiled_step = CompiledGuidance(self.scorer)
        return self._compiled_step

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Execute `n_action_steps` of each chunk, then replan from a new observation."""
        if self._rtc_enabled():
            raise ValueError("prefflow: RTC is enabled (`rtc_config`), but select_action executes whole chunks "
                             "without it. Use `predict_action_chunk` with RTC's arguments (lerobot-rollout "
                             "--inference.type=rtc does), or set `rtc_config` to null.")
        self.eval()
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()
