"""`flowdagger`: FlowDAgger's latent-space steering of a frozen LeRobot flow policy, as a PreferenceFlow baseline.

FlowDAgger (microsoft/FlowDAgger) never updates the base. A small steering network maps the observation to the
initial noise of the base's sampler; it is trained by MSE on expert chunks mapped back to noise by inverting the
sampler (`lerobot_prefflow.inversion`, FlowDAgger's `perstep_fp`). Here the expert chunks are the human chunks of
the pairs dataset that `prefflow-pairs` writes, so FlowDAgger and PreferenceFlow learn from the same takeovers:

* target chunk: the base's own sample at the window's observation (noise seeded by dataset index) with the chunk
  steps [o, o + K) replaced by the K human actions (normalised; the padded dims keep the base's values, which
  the base can reproduce). The human window alone fixes only K of H steps; the base's own continuation is the
  closest chunk it can actually produce.
* inversion through the base's velocity at its sampling step count; a pair whose inverted noise re-samples the
  human window with MSE above `inversion_mse_threshold` is dropped (FlowDAgger drops them from its buffer).
* inverted noise cached per dataset index (`batch["index"]`): each pair is inverted once per run, since the base
  and the target never change.

Deployment samples the frozen base (LeRobot's `euler_integrate` over the base's velocity, bit-identical to its own
`sample_actions` given the same noise) from α·steer(s) + √(1 − α²)·ε. Like `prefflow`, the policy holds the base
outside its module tree, so the base is never optimised, put in train mode or saved; a checkpoint is the steering
network only.
"""

from __future__ import annotations

import math
from collections import deque

import torch
from torch import Tensor, nn

from lerobot.policies.chunk import ChunkPolicySpec, ExecutionMode
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.pretrained import PreTrainedPolicy

from ...backbones.protocol import EncodedObservation
from ...data.schema import HUMAN_CHUNK, ROLE, ROLE_PAIR
from ...inversion import euler_sample, invert_euler_perstep_fp
from ..frozen_base import FrozenBaseMixin
from .configuration_flowdagger import FlowDAggerConfig


def pooled_features(tokens: Tensor, mask: Tensor) -> Tensor:
    """Mean of the valid prefix tokens, (B, P, D) + (B, P) → (B, D): one vector per observation, whatever its
    prompt length (the padding tokens carry no observation)."""
    weights = mask.to(tokens.dtype)[..., None]
    return (tokens * weights).sum(1) / weights.sum(1).clamp_min(1.0)


def steered_noise(steer: Tensor, eps: Tensor, alpha: float) -> Tensor:
    """α·steer + √(1 − α²)·ε: unit variance per element when steer and ε are, α = 1 steer itself, α = 0 ε itself
    (returned as is, so the base's sampler sees exactly the noise it would otherwise get)."""
    if alpha == 0.0:
        return eps
    if alpha == 1.0:
        return steer
    return alpha * steer + math.sqrt(1.0 - alpha * alpha) * eps


def target_chunks(base_chunk: Tensor, human: Tensor, offset: int) -> Tensor:
    """The base's chunk (N, H, padded A) with steps [o, o + K) of its real dims replaced by the human's (N, K, A)."""
    k, a = human.shape[1], human.shape[2]
    target = base_chunk.clone()
    target[:, offset:offset + k, :a] = human.to(target.dtype)
    return target


def select_rows(batch: dict, rows: Tensor, batch_size: int) -> dict:
    """The batch restricted to `rows`: tensors and lists with one entry per sample are indexed, the rest kept."""
    picked = {}
    index_list = rows.tolist()
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == batch_size:
            picked[key] = value[rows.to(value.device)]
        elif isinstance(value, list | tuple) and len(value) == batch_size:
            picked[key] = [value[i] for i in index_list]
        else:
            picked[key] = value
    return picked


class SteeringNetwork(nn.Module):
    """Pooled frozen features (B, D) → initial noise (B, H, padded A): LayerNorm, `depth` GELU layers, a linear
    head (FlowDAgger's MLP over a frozen encoder; unbounded output, since the targets are Gaussian noise)."""

    def __init__(self, in_dim: int, chunk_size: int, noise_dim: int, width: int, depth: int):
        super().__init__()
        layers: list[nn.Module] = [nn.LayerNorm(in_dim)]
        dim = in_dim
        for _ in range(depth):
            layers += [nn.Linear(dim, width), nn.GELU()]
            dim = width
        layers.append(nn.Linear(dim, chunk_size * noise_dim))
        self.net = nn.Sequential(*layers)
        self.shape = (chunk_size, noise_dim)

    def forward(self, features: Tensor) -> Tensor:
        return self.net(features).view(features.shape[0], *self.shape)


class FlowDAggerPolicy(FrozenBaseMixin, PreTrainedPolicy):
    """A frozen flow-matching base (pi05, pi0, SmolVLA) steered through its initial noise (FlowDAgger)."""

    config_class = FlowDAggerConfig
    name = "flowdagger"

    def __init__(self, config: FlowDAggerConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config

        # The frozen base, verified and fingerprinted exactly as prefflow's; shapes checked against it.
        self.attach_frozen_base(config, "steering network")
        chunk = self.backbone.chunk_size
        self.check_base_shapes(config, dataset_meta)

        # The only trainable part.
        self.steering = SteeringNetwork(self.backbone.conditioning_dim, chunk, self.backbone.padded_action_dim,
                                        config.steering_width, config.steering_depth).to(self.backbone.device)
        # dataset index → (inverted noise (H, padded A) on CPU, re-sampled MSE of the human window)
        self._inverted: dict[int, tuple[Tensor, float]] = {}
        self.reset()

    # ----------------------------------------------------------------------------------------------------------
    @property
    def num_steps(self) -> int:
        return self.config.num_inference_steps or self.backbone.num_inference_steps

    def get_optim_params(self) -> dict:
        return self.steering.parameters()

    def reset(self):
        self._action_queue = deque(maxlen=self.config.n_action_steps)

    def chunk_inference_spec(self) -> ChunkPolicySpec:
        """The frozen base's horizon (the config has no `chunk_size` of its own); no RTC."""
        return ChunkPolicySpec(prediction_steps=self.backbone.chunk_size, execution_steps=self.config.n_action_steps,
                               modes=(ExecutionMode.CHUNK,), training_max_delay=0)

    # ---------------------------------------------------------------------------------------------- steering
    def steer(self, encoded: EncodedObservation) -> Tensor:
        """steer(s): the predicted initial noise (B, H, padded A) from the base's encoding of the observation."""
        return self.steering(pooled_features(encoded.tokens, encoded.mask))

    def initial_noise(self, encoded: EncodedObservation, eps: Tensor | None = None) -> Tensor:
        """α·steer(s) + √(1 − α²)·ε, ε the given noise or the base's own draw (not drawn at α = 1)."""
        alpha = self.config.steer_weight
        if alpha != 1.0 and eps is None:
            eps = self.backbone.sample_noise(encoded.batch_size, encoded.tokens.device)
        steer = self.steer(encoded) if alpha != 0.0 else None
        return steered_noise(steer, eps, alpha)

    # ---------------------------------------------------------------------------------------------- inversion
    def _target_noise(self, seeds: list[int], device: torch.device) -> Tensor:
        """The base's noise for each pair's target chunk, from a generator seeded per pair (CPU, reproducible)."""
        shape = (self.backbone.chunk_size, self.backbone.padded_action_dim)
        offset = self.config.target_noise_seed * 1_000_003
        return torch.stack([torch.randn(shape, generator=torch.Generator().manual_seed(offset + seed))
                            for seed in seeds]).to(device)

    @torch.no_grad()
    def invert_pairs(self, encoded: EncodedObservation, human: Tensor, seeds: list[int]) -> tuple[Tensor, Tensor]:
        """Inverted noise (N, H, padded A) and re-sampled MSE (N,) of the human window, for N encoded pairs with
        human chunks (N, K, A) in normalised action units."""
        cfg, steps = self.config, self.num_steps

        def velocity(x_t: Tensor, t: Tensor) -> Tensor:
            return self.backbone.velocity(encoded, x_t, t)

        device = encoded.tokens.device
        base_chunk = euler_sample(velocity, self._target_noise(seeds, device), steps)
        target = target_chunks(base_chunk, human.to(device), cfg.scored_offset)
        noise = invert_euler_perstep_fp(velocity, target, steps, cfg.inversion_fp_iters)
        window = slice(cfg.scored_offset, cfg.scored_offset + human.shape[1])
        resampled = euler_sample(velocity, noise, steps)[:, window, : human.shape[2]]
        mse = (resampled - human.to(device)).pow(2).mean(dim=(1, 2))
        return noise, torch.where(torch.isfinite(mse), mse, torch.full_like(mse, math.inf))

    def _pair_targets(self, batch: dict[str, Tensor], encoded: EncodedObservation, rows: Tensor
                      ) -> tuple[Tensor, Tensor, int]:
        """Inverted noise and MSE of the pairs at `rows`, from the cache where inverted before; the rest inverted
        now (and cached when the batch carries dataset indices). Returns them and how many were inverted now."""
        k, batch_size = self.config.scored_steps, encoded.batch_size
        keys = batch["index"].reshape(-1)[rows].tolist() if "index" in batch else None
        todo = [i for i, key in enumerate(keys) if key not in self._inverted] if keys is not None \
            else list(range(len(rows)))
        fresh: dict[int, tuple[Tensor, float]] = {}
        if todo:
            todo_rows = rows[todo]
            # Reuse this batch's prefix pass when all its rows are inverted; otherwise one more prefix pass over
            # just those rows, far cheaper than inverting the others (N·(fp_iters + 3) velocity passes a row).
            sub = encoded if len(todo_rows) == batch_size else self.backbone.encode(
                select_rows(batch, todo_rows, batch_size))
            human = batch[HUMAN_CHUNK][todo_rows.to(batch[HUMAN_CHUNK].device), :k].float()
            seeds = [keys[i] for i in todo] if keys is not None else todo_rows.tolist()
            noise, mse = self.invert_pairs(sub, human, seeds)
            for j, i in enumerate(todo):
                fresh[i] = (noise[j].cpu(), float(mse[j]))
                if keys is not None:
                    self._inverted[keys[i]] = fresh[i]
        entries = [fresh[i] if i in fresh else self._inverted[keys[i]] for i in range(len(rows))]
        device = encoded.tokens.device
        return (torch.stack([entry[0] for entry in entries]).to(device),
                torch.tensor([entry[1] for entry in entries], device=device), len(todo))

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """FlowDAgger's BC objective: MSE of steer(s) to the inverted noise of the kept pairs (role 1 only;
        anchors carry no takeover)."""
        if reduction != "mean":
            raise ValueError("flowdagger: per-sample weighting (`--sample_weighting`) is not supported.")
        missing = [key for key in (HUMAN_CHUNK, ROLE) if key not in batch]
        if missing:
            raise KeyError(f"flowdagger: the batch has no {missing}; train on a dataset made by `prefflow-pairs`.")
        with torch.no_grad():
            encoded = self.backbone.encode(batch)
        predicted = self.steer(encoded)
        rows = (batch[ROLE].reshape(-1) == ROLE_PAIR).nonzero().flatten().cpu()
        logs: dict[str, float] = {"n_pairs": float(len(rows))}
        if len(rows) == 0:
            loss = predicted.sum() * 0.0  # keeps the step on the graph
            logs.update(loss=0.0, kept_fraction=0.0, n_kept=0.0, n_inverted=0.0)
            return loss, logs
        noise, mse, inverted_now = self._pair_targets(batch, encoded, rows)
        kept = mse <= self.config.inversion_mse_threshold
        if kept.any():
            loss = nn.functional.mse_loss(predicted[rows.to(predicted.device)][kept], noise[kept])
        else:
            loss = predicted.sum() * 0.0
        finite = torch.isfinite(mse)
        logs.update(loss=loss.item(), kept_fraction=float(kept.float().mean()), n_kept=float(kept.sum()),
                    n_inverted=float(inverted_now), n_cached=float(len(self._inverted)),
                    inversion_mse=float(mse[finite].mean()) if finite.any() else math.inf)
        return loss, logs

    # ---------------------------------------------------------------------------------------------- deployment
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """A chunk (B, H, A) in normalised action coordinates: the frozen base sampled from the steered noise.

        `noise` is ε (B, H, padded A), the random part of α·steer(s) + √(1 − α²)·ε (ignored at α = 1); at α = 0
        the result is bit-identical to the base's `predict_action_chunk(batch, noise=ε)`.
        """
        self.eval()
        encoded = self.backbone.encode(batch)
        x_1 = self.initial_noise(encoded, noise)
        chunk = euler_integrate(lambda x_t, t: self.backbone.velocity(encoded, x_t, t), x_1, self.num_steps)
        return chunk[:, :, : self.backbone.action_dim]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Execute `n_action_steps` of each chunk, then replan from a new observation."""
        self.eval()
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()
