"""Configuration of the `flowdagger` baseline: FlowDAgger (microsoft/FlowDAgger, arXiv 2607.08877) on a frozen
LeRobot flow policy, trained on the same pairs dataset as `prefflow`.

The base is never updated. A steering network predicts the initial noise of the base's sampler from the base's own
encoding of the observation; its targets are the human chunks mapped back to noise by inverting the sampler
(`lerobot_prefflow.inversion`). Defaults follow FlowDAgger's `train_flowdagger.py` where it has them
(`perstep_fp` inversion, `fp_per_step=5`, `inversion_mse_threshold=1e-3`, steering MLP 2×256, BC lr 1e-4, Adam).
"""

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

from ...backbones.protocol import FEATURE_SOURCES, FeatureSource
from ..frozen_base_config import FrozenBaseConfigMixin


@PreTrainedConfig.register_subclass("flowdagger")
@dataclass
class FlowDAggerConfig(FrozenBaseConfigMixin, PreTrainedConfig):
    """Args (beyond LeRobot's common ones):
        base_path, base_revision, base_fingerprint, allow_base_mismatch: the frozen base, as for `prefflow`.
        scored_steps: K, the human chunk's length used as the target's window.
        scored_offset: o, where the K human steps sit in the base's chunk (the pairs' `--scored_offset`).
        feature_source: which frozen prefix tokens are pooled into the steering network's input.
        steering_width, steering_depth: the steering MLP's hidden width and number of hidden layers.
        inversion_fp_iters: fixed-point iterations per Euler step of the inversion (0 = reverse Euler).
        inversion_mse_threshold: a pair is dropped when re-sampling its inverted noise misses the human chunk's K
            steps by more than this MSE (normalised action units).
        target_noise_seed: seeds the base sample that fills the target chunk outside the human window (per
            dataset index, so a pair's target is the same in every epoch and run).
        steer_weight: α ∈ [0, 1]; deployment samples the base from α·steer(s) + √(1 − α²)·ε, ε ~ N(0, I).
            α = 1 is FlowDAgger's deterministic steering, α = 0 the base itself; tune it on validation like λ.
        num_inference_steps: the flow steps used to invert and to sample (None: the base's own; the inversion is
            only exact for the step count it inverted).
        n_action_steps: actions executed per chunk before replanning.
    """

    # --- The frozen base -------------------------------------------------------------------------------------
    base_path: str | None = None
    base_revision: str | None = None
    base_fingerprint: str | None = None  # recorded when the steering net is created; another base is refused
    allow_base_mismatch: bool = False

    # --- Data --------------------------------------------------------------------------------------------------
    scored_steps: int = 10  # K
    scored_offset: int = 0

    # --- Steering network s ↦ noise (H, padded action dim) -------------------------------------------------------
    feature_source: FeatureSource = "prefix_hidden_states"
    steering_width: int = 256  # FlowDAgger's hidden_dims=(256, 256)
    steering_depth: int = 2

    # --- Inversion (FlowDAgger's defaults) ------------------------------------------------------------------------
    inversion_fp_iters: int = 5  # --fp_per_step
    inversion_mse_threshold: float = 1e-3  # --inversion_mse_threshold
    target_noise_seed: int = 0

    # --- Sampling ------------------------------------------------------------------------------------------------
    steer_weight: float = 1.0  # α
    num_inference_steps: int | None = None
    n_action_steps: int = 10

    # --- Training --------------------------------------------------------------------------------------------------
    optimizer_lr: float = 1e-4  # FlowDAgger's bc_lr
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0  # FlowDAgger: plain Adam
    optimizer_grad_clip_norm: float = 10.0

    # The base's own normaliser (kept in the processors, as for prefflow) does all normalisation.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    def __post_init__(self):
        super().__post_init__()
        self.drop_training_only_features()
        positive = {"scored_steps": self.scored_steps, "steering_width": self.steering_width,
                    "steering_depth": self.steering_depth, "n_action_steps": self.n_action_steps}
        for name, value in positive.items():
            if value <= 0:
                raise ValueError(f"flowdagger: `{name}` must be > 0, got {value}.")
        if self.scored_offset < 0 or self.inversion_fp_iters < 0:
            raise ValueError(f"flowdagger: `scored_offset` and `inversion_fp_iters` must be ≥ 0, got "
                             f"{self.scored_offset} and {self.inversion_fp_iters}.")
        if not self.inversion_mse_threshold > 0:
            raise ValueError(f"flowdagger: `inversion_mse_threshold` must be > 0, got {self.inversion_mse_threshold}.")
        if not 0.0 <= self.steer_weight <= 1.0:
            raise ValueError(f"flowdagger: `steer_weight` (α) must be in [0, 1], got {self.steer_weight}.")
        if self.num_inference_steps is not None and self.num_inference_steps <= 0:
            raise ValueError(f"flowdagger: `num_inference_steps` must be > 0 or null, got {self.num_inference_steps}.")
        if self.feature_source not in FEATURE_SOURCES:
            raise ValueError(
                f"flowdagger: `feature_source` must be one of {FEATURE_SOURCES}, got {self.feature_source!r}.")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, betas=self.optimizer_betas, eps=self.optimizer_eps,
                           weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None  # constant lr, as FlowDAgger's default (no decay_steps)
