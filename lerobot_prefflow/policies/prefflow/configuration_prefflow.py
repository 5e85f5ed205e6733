"""Configuration of the `prefflow` policy (PreferenceFlow on a frozen LeRobot pi05).

Defaults follow the paper where it states them (K = 10 scored steps, 10 executed steps per chunk, Euler sampling
with the base's step count); the rest are starting points to tune on validation episodes.
"""

import contextlib
import json
import logging
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from ...backbones.protocol import FEATURE_SOURCES, FeatureSource
from ...guidance_config import FLAT_FIELDS, GuidanceConfig, nest_flat_fields
from ..frozen_base_config import FrozenBaseConfigMixin

logger = logging.getLogger(__name__)

# Fields that existed only for the paper's experiments and moved out of the policy (docs/flags.md, "Removed
# flags"): name → (its default, where it went). A checkpoint whose config.json holds one at its default, or a
# training-only one at any value, loads with a warning; one that would change how the policy acts refuses. (The
# old flat guidance fields were renamed, not removed: `guidance_config.FLAT_FIELDS`.)
REMOVED_FIELDS: dict[str, tuple[object, str]] = {
    "label_flip_fraction": (0.0, "a pairs-dataset transform: lerobot_prefflow.experiments.label_flips."
                                 "write_label_flipped_pairs (prefflow-bench's `random_labels` scorer variant)"),
    "label_flip_seed": (0, "the `seed` of lerobot_prefflow.experiments.label_flips.write_label_flipped_pairs"),
    "action_offset": (None, "a policy wrapper: lerobot_prefflow.experiments.controls.ConstantCorrection(policy, "
                            "offset, scale), e.g. LeRobotPolicyAdapter(..., wrap=...)"),
    "action_offset_scale": (1.0, "the `scale` of lerobot_prefflow.experiments.controls.ConstantCorrection"),
    "shuffle_context": (False, "a policy wrapper: lerobot_prefflow.experiments.controls.shuffled_context(policy), "
                               "e.g. LeRobotPolicyAdapter(..., wrap=shuffled_context)"),
    "objective": ("preference", "the `qgf` policy type for the QGF baseline's outcome critic: lerobot-train "
                                "--policy.type=qgf (lerobot_prefflow.policies.qgf)"),
    "temporal_self_attention": (False, "the `prefflow_temporal` policy type for the temporal-self-attention "
                                       "ablation: lerobot-train --policy.type=prefflow_temporal "
                                       "(lerobot_prefflow.policies.prefflow_temporal)"),
}
# The weights hold their effect already; deployment never read them.
TRAINING_ONLY_REMOVED = ("label_flip_fraction", "label_flip_seed", "objective")
PREFFLOW_FAMILY = ("prefflow", "qgf", "prefflow_temporal")  # policy types whose config is a PrefflowConfig
_warned_removed: set[str] = set()


def migrate_removed_fields(raw: dict, where: str = "config.json") -> dict:
    """`raw` (a prefflow config as a dict) without `REMOVED_FIELDS`: each is dropped with a warning when at its
    default or training-only; a deployment control set to act raises, naming its replacement. The old flat
    guidance fields move into `guidance` (`guidance_config.FLAT_FIELDS`), with one warning."""
    raw, moved = nest_flat_fields(raw)
    if raw.get("temporal_self_attention") is True and raw.get("type") == "prefflow":
        # The weights hold the ablation's attention layers: the checkpoint is a `prefflow_temporal` one.
        raw = {**raw, "type": "prefflow_temporal"}
        raw.pop("temporal_self_attention")
        logger.warning("prefflow: an older %s sets `temporal_self_attention=true`; it loads as the "
                       "`prefflow_temporal` policy type (docs/flags.md). Re-save it to update: "
                       "PrefflowConfig.from_pretrained(path).save_pretrained(path).", where)
    if moved and "guidance" not in _warned_removed:
        _warned_removed.add("guidance")
        logger.warning("prefflow: reading the flat guidance fields of an older %s as `guidance.*`: %s "
                       "(docs/flags.md). Re-save it to update: PrefflowConfig.from_pretrained(path)"
                       ".save_pretrained(path).", where, ", ".join(f"{n} → guidance.{FLAT_FIELDS[n]}" for n in moved))
    for name, (default, replacement) in REMOVED_FIELDS.items():
        if name not in raw:
            continue
        value = raw.pop(name)
        if value != default and name not in TRAINING_ONLY_REMOVED:
            raise ValueError(f"prefflow: {where} sets `{name}={value}`, a field PrefflowConfig no longer has (it was "
                             f"an experiment's control). Remove it and use {replacement}; see docs/flags.md.")
        if name not in _warned_removed:
            _warned_removed.add(name)
            logger.warning("prefflow: ignoring `%s=%s` from an older %s: PrefflowConfig no longer has it; it is now "
                           "%s (docs/flags.md).", name, value, where, replacement)
    return raw


def removed_flags_error(args: Iterable[str], prefix: str = "--policy.") -> str | None:
    """The error for `REMOVED_FIELDS` given as flags to a prefflow-family policy (`--policy.type=prefflow|qgf`,
    or `--policy.path` to such a checkpoint), naming each one's replacement; None when there are none. Other
    policies are left alone: a name such as `objective` is a field of LeRobot's own multi_task_dit."""
    args = list(args)
    values = {a[len(prefix):].partition("=")[0]: a.partition("=")[2] for a in args if a.startswith(prefix)}
    policy_type = values.get("type")
    if policy_type is None and values.get("path"):
        config_json = Path(values["path"]) / "config.json"
        with contextlib.suppress(OSError, ValueError):
            policy_type = json.loads(config_json.read_text()).get("type") if config_json.is_file() else None
    if policy_type not in PREFFLOW_FAMILY:
        return None
    found = [f"`{prefix}{name}` is now {REMOVED_FIELDS[name][1]}" for name in values if name in REMOVED_FIELDS]
    return f"prefflow: these flags were removed from the policy: {'; '.join(found)} (docs/flags.md)." \
        if found else None


InferenceMode = Literal["guided", "rerank", "base"]


@PreTrainedConfig.register_subclass("prefflow")
@dataclass
class PrefflowConfig(FrozenBaseConfigMixin, PreTrainedConfig):
    # --- The frozen base -------------------------------------------------------------------------------------
    # A pi05-family checkpoint: a local `pretrained_model` folder or a Hub id. Never trained, never saved here.
    base_path: str | None = None
    base_revision: str | None = None
    # SHA-256 of the base weights, recorded when the scorer is created; loading on another base is refused.
    base_fingerprint: str | None = None
    allow_base_mismatch: bool = False

    # --- Scorer F(s, a[0:K]) ---------------------------------------------------------------------------------
    scored_steps: int = 10  # K
    # The chunk window the scorer was trained on: steps [scored_offset, scored_offset + K) of a base chunk sampled
    # at the window's first frame (`prefflow-pairs --scored_offset`; 0 = the first K steps). lerobot-train refuses
    # a pairs dataset converted with another offset. At inference the scored window starts at RTC's
    # `inference_delay` (the first action the RTC queue executes; 0 in sync inference), and a delay other than
    # this offset is logged once per value (lerobot_prefflow/guidance.py, "Real-time chunking").
    scored_offset: int = 0
    scorer_width: int = 128
    scorer_heads: int = 4
    scorer_layers: int = 1
    scorer_dropout: float = 0.0
    # Which frozen tokens the scorer reads: pi05's prefix input embeddings or its prefix hidden states.
    feature_source: FeatureSource = "prefix_hidden_states"
    # Not a field: the architecture of the type. The `prefflow_temporal` ablation (policies/prefflow_temporal)
    # adds self-attention among the K action tokens before the score heads.
    temporal_self_attention: ClassVar[bool] = False

    # --- Objective (all in the base's normalised action coordinates) -----------------------------------------
    temperature: float = 1.0  # τ of the Bradley-Terry likelihood
    grad_cap: float = 1.0  # g_max
    lambda_cap: float = 1.0
    lambda_zero: float = 0.1
    anchor_noise_std: float = 0.05  # σ_a of the zero-gradient anchors
    # An extension of the paper's objective (0 = the paper's): each pair's human chunk must also beat the human
    # chunk of a pair from another takeover episode (another pairs-dataset episode in the batch), scored at this pair's state, weighted by this. Bradley–Terry
    # alone rewards any difference between human and robot chunks, including ones common to every state (press
    # deeper, move slower); this term is won only by reading the state.
    lambda_cross_state: float = 0.0

    # --- Sampling --------------------------------------------------------------------------------------------
    # "guided" (the base's flow corrected by the scorer's gradient, per `guidance`), "rerank" (the best of
    # `rerank_candidates` unguided base samples by the scorer) or "base" (the frozen base alone).
    inference_mode: InferenceMode = "guided"
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)  # --policy.guidance.<name>; guidance_config.py
    rerank_candidates: int = 5
    num_inference_steps: int | None = None  # None: the base's own
    n_action_steps: int = 10  # actions executed per chunk before replanning
    # Real-time chunking, as on PI05Config: `lerobot-rollout --inference.type=rtc` sets it (its `--inference.rtc.*`)
    # and calls `init_rtc_processor()`; None in sync inference and lerobot-eval.
    rtc_config: RTCConfig | None = None

    # --- Training --------------------------------------------------------------------------------------------
    # Encode every training frame with the frozen base once and reuse it (see lerobot_prefflow.feature_cache):
    # a training step then costs only the scorer. float16 is compact; float32 reproduces uncached training.
    use_feature_cache: bool = False
    feature_cache_dtype: Literal["float16", "float32"] = "float16"
    feature_cache_dir: str | None = None  # default: ~/.cache/lerobot-prefflow/features
    optimizer_lr: float = 3e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 100
    scheduler_decay_steps: int = 5_000
    scheduler_decay_lr: float = 3e-5

    # The base's own normaliser (kept in the processors) does all normalisation; the standard step is a no-op.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    def __post_init__(self):
        super().__post_init__()
        self.drop_training_only_features()  # also for checkpoints saved before this rule
        positive = {
            "scored_steps": self.scored_steps, "scorer_width": self.scorer_width, "scorer_heads": self.scorer_heads,
            "scorer_layers": self.scorer_layers, "temperature": self.temperature,
            "rerank_candidates": self.rerank_candidates, "n_action_steps": self.n_action_steps,
        }
        for name, value in positive.items():
            if value <= 0:
                raise ValueError(f"prefflow: `{name}` must be > 0, got {value}.")
        non_negative = {
            "scored_offset": self.scored_offset, "grad_cap": self.grad_cap, "lambda_cap": self.lambda_cap,
            "lambda_zero": self.lambda_zero, "anchor_noise_std": self.anchor_noise_std,
        }
        for name, value in non_negative.items():
            if value < 0:
                raise ValueError(f"prefflow: `{name}` must be ≥ 0, got {value}.")
        if self.scorer_width % self.scorer_heads:
            raise ValueError(
                f"prefflow: `scorer_width` ({self.scorer_width}) must be divisible by `scorer_heads` "
                f"({self.scorer_heads})."
            )
        if self.inference_mode not in ("guided", "rerank", "base"):
            raise ValueError(
                f"prefflow: `inference_mode` must be 'guided', 'rerank' or 'base', got {self.inference_mode!r}."
            )
        if self.feature_cache_dtype not in ("float16", "float32"):
            raise ValueError(
                f"prefflow: `feature_cache_dtype` must be float16 or float32, got {self.feature_cache_dtype!r}.")
        if self.lambda_cross_state < 0:
            raise ValueError(f"prefflow: `lambda_cross_state` must be >= 0, got {self.lambda_cross_state}.")
        if self.feature_source not in FEATURE_SOURCES:
            raise ValueError(
                f"prefflow: `feature_source` must be one of {FEATURE_SOURCES}, got {self.feature_source!r}.")
        if self.num_inference_steps is not None:
            if self.num_inference_steps <= 0:
                raise ValueError(f"prefflow: `num_inference_steps` must be > 0 or null, got "
                                 f"{self.num_inference_steps}.")
            self.guidance.schedule_spec().check(self.num_inference_steps)  # else the policy checks the base's

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """LeRobot's loader, with an older config.json migrated first (`migrate_removed_fields`)."""
        path = Path(str(pretrained_name_or_path))
        if not (path / "config.json").is_file():
            return super().from_pretrained(pretrained_name_or_path, **kwargs)
        raw = json.loads((path / "config.json").read_text())
        if not set(raw) & (set(REMOVED_FIELDS) | set(FLAT_FIELDS)):
            return super().from_pretrained(pretrained_name_or_path, **kwargs)
        raw = migrate_removed_fields(raw, f"{path}/config.json")
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "config.json").write_text(json.dumps(raw))
            config = super().from_pretrained(tmp, **kwargs)
        config.pretrained_path = path
        return config

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )
