"""Table IV's controls, which tell a state-aware scorer from a state-independent push, and how the benchmark runs them.

Neither is a field of `PrefflowConfig`: each wraps a loaded prefflow policy (`LeRobotPolicyAdapter(...,
wrap=...)`), so the checkpoint is the full scorer's, deployed as every other method is.

- *Constant correction* (`ConstantCorrection`): the frozen base (`inference_mode=base`) plus one offset on every
  action, the mean (human − robot) action difference over a pairs dataset, scaled; no scorer, no observation.
  `mean_pair_difference` computes it, `normalised_offset` maps it into the base's normalised action units, and
  `offset_actions` is what the wrapper does to every chunk.
- *Shuffled context* (`shuffled_context`, `ContextShuffle`): the trained scorer guides with another episode's
  conditioning features, so its correction can no longer follow the state.

The constant correction also deploys without a wrapper, as a step of a checkpoint's postprocessor
(`policies/action_offset.py`, `write_constant_correction_checkpoint`): Meta-World, which evaluates only through
`lerobot-eval --policy.path`, runs it that way; the insertion benchmark keeps the wrapper (the same arithmetic,
`add_action_offset`).

The benchmark names a control in an evaluation's overrides (`CONTROL_KEYS`: `action_offset`,
`action_offset_scale`, `shuffle_context`, as the stage keys have always named them); `split_controls` turns them
into the wrapper and leaves the rest as `--policy.*` config overrides.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_prefflow.backbones.protocol import EncodedObservation
from lerobot_prefflow.data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, ROLE_PAIR
from lerobot_prefflow.policies.action_offset import add_action_offset
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

CONTROL_KEYS = ("action_offset", "action_offset_scale", "shuffle_context")


def offset_actions(chunk: Tensor, offset: list[float] | None, scale: float = 1.0) -> Tensor:
    """`chunk` (B, H, A) with `scale · offset` (A,) added to every action; unchanged when `offset` is None. The
    same arithmetic as the postprocessor step that deploys the constant correction (`policies/action_offset.py`)."""
    if offset is None:
        return chunk
    return add_action_offset(chunk, offset, scale)


class ContextShuffle:
    """Each row of a batch gets another row's conditioning: row i reads row i − 1 (a rotation, so no row keeps
    its own). Evaluation steps several episodes as one batch, so that is another episode's state.

    A batch of one (the last episode of a wave still running) reads a row of the latest batch of several: the
    row after the one nearest to it, since the nearest is, with the features of a jammed or settling peg, this
    episode's own state one chunk earlier. A policy that has never seen a batch of several refuses.
    """

    def __init__(self):
        self._bank: tuple[Tensor, Tensor] | None = None

    def __call__(self, encoded: EncodedObservation) -> EncodedObservation:
        tokens, mask = encoded.tokens, encoded.mask
        if encoded.batch_size >= 2:
            self._bank = (tokens.detach().clone(), mask.clone())
            order = torch.roll(torch.arange(encoded.batch_size, device=tokens.device), 1)
            return dataclasses.replace(encoded, tokens=tokens[order], mask=mask[order])
        if self._bank is None:
            raise ValueError("prefflow: the shuffled-context control gives each episode another episode's features, so it needs "
                             "batches of ≥ 2 episodes; evaluate with a batch size ≥ 2 (prefflow-bench's "
                             "eval_batch_size, `lerobot-eval --eval.batch_size`).")
        bank_tokens, bank_mask = self._bank
        if bank_tokens.shape[1:] != tokens.shape[1:]:
            raise ValueError(f"prefflow: the shuffled-context control kept features of shape {tuple(bank_tokens.shape[1:])} "
                             f"but this observation's are {tuple(tokens.shape[1:])}; use one task per policy.")
        row = (int(_pooled_distance(bank_tokens, bank_mask, tokens, mask).argmin()) + 1) % bank_tokens.shape[0]
        return dataclasses.replace(encoded, tokens=bank_tokens[row:row + 1], mask=bank_mask[row:row + 1])


def _pooled_distance(bank: Tensor, bank_mask: Tensor, tokens: Tensor, mask: Tensor) -> Tensor:
    """Distance of the masked mean token of each bank row to the one observation's, (N,)."""
    def pooled(t: Tensor, m: Tensor) -> Tensor:
        w = m.to(t.dtype)[..., None]
        return (t * w).sum(1) / w.sum(1).clamp_min(1.0)

    return (pooled(bank.float(), bank_mask) - pooled(tokens.float(), mask)).norm(dim=1)


def mean_pair_difference(pairs_root: str | Path, scored_steps: int | None = None) -> Tensor:
    """Mean (human − robot) action over every pair and chunk step of a pairs dataset, (A,), in the robot's action
    units (as the chunks are stored); anchors and outcome rows are left out. `scored_steps`: the first K steps."""
    import pandas as pd

    files = sorted((Path(pairs_root) / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no parquet files under {pairs_root}/data: pass the root of a pairs dataset "
                                "written by `prefflow-pairs`.")
    diffs = []
    for f in files:
        df = pd.read_parquet(f, columns=[HUMAN_CHUNK, ROBOT_CHUNK, ROLE])
        # Plain lists: the columns are the datasets library's array extension type, which pandas cannot index.
        for role, human, robot in zip(list(df[ROLE]), list(df[HUMAN_CHUNK]), list(df[ROBOT_CHUNK]), strict=True):
            if float(np.asarray(role).reshape(-1)[0]) != ROLE_PAIR:
                continue
            h, r = (np.stack([np.asarray(step, dtype=np.float64) for step in c]) for c in (human, robot))
            diffs.append((h - r)[:scored_steps])
    if not diffs:
        raise ValueError(f"the pairs dataset {pairs_root} holds no pairs (role 1): record takeovers and convert them "
                         "with `prefflow-pairs` first.")
    return torch.as_tensor(np.concatenate(diffs).mean(0), dtype=torch.float32)


def normalised_offset(preprocessor, raw_offset: Tensor) -> list[float]:
    """`raw_offset` (A,) in the robot's action units → the base's normalised action units (what
    `action_offset` takes), through the prefflow preprocessor's chunk normaliser (the base's action statistics).

    The normalisers are affine per dim, so the difference of two normalised actions is the normalised difference.
    """
    from lerobot.lerobot_types import TransitionKey

    from lerobot_prefflow.policies.prefflow.processor_prefflow import ChunkNormalizerProcessorStep

    steps = [s for s in preprocessor.steps if isinstance(s, ChunkNormalizerProcessorStep)]
    if not steps:
        raise ValueError("the preprocessor has no prefflow chunk normaliser: pass the preprocessor of a prefflow "
                         "policy (`make_prefflow_pre_post_processors`).")
    raw = torch.stack([torch.zeros_like(raw_offset), raw_offset])[None]  # (1, 2, A): a chunk of 0 and the offset
    out = steps[0]({TransitionKey.OBSERVATION: {HUMAN_CHUNK: raw}})[TransitionKey.OBSERVATION][HUMAN_CHUNK]
    return (out[0, 1] - out[0, 0]).tolist()


class ConstantCorrection:
    """A policy whose every chunk (normalised action units) is shifted by `scale · offset` (one value per real
    action dim), in any mode. It delegates everything else to the wrapped policy and keeps its own action queue,
    so `select_action` (lerobot-eval's path) and `predict_action_chunk` (the batched evaluation's) both shift."""

    def __init__(self, policy, offset: list[float], scale: float = 1.0):
        action_dim = getattr(getattr(policy, "backbone", None), "action_dim", None)
        if action_dim is not None and len(offset) != action_dim:
            raise ValueError(f"prefflow: the constant correction has {len(offset)} values but the base acts in "
                             f"{action_dim} dims; give one offset per action dim.")
        self.policy, self.offset, self.scale = policy, list(offset), float(scale)
        self._queue: list[Tensor] = []

    def __getattr__(self, name: str):
        return getattr(self.__dict__["policy"], name)

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return offset_actions(self.policy.predict_action_chunk(batch, **kwargs), self.offset, self.scale)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.policy.config.n_action_steps]
            self._queue = list(chunk.transpose(0, 1))
        return self._queue.pop(0)

    def reset(self) -> None:
        self.policy.reset()
        self._queue = []

    def eval(self):
        self.policy.eval()
        return self


def shuffled_context(policy):
    """`policy` (prefflow, guided) with its scorer reading another episode's features (`ContextShuffle`), through
    the policy's public `scorer_view` hook; returns the same policy."""
    if not isinstance(policy.config, PrefflowConfig) or policy.config.inference_mode != "guided":
        raise ValueError("prefflow: the shuffled-context control shuffles what guidance reads; it needs a prefflow "
                         f"policy with `inference_mode=guided`, got {getattr(policy.config, 'inference_mode', None)!r}.")
    policy.scorer_view = ContextShuffle()
    return policy


def constant_correction_of(overrides: dict) -> tuple[list[float], float] | None:
    """The constant correction's (offset, scale) that benchmark overrides name, or None."""
    offset = overrides.get("action_offset")
    return None if offset is None else (offset, overrides.get("action_offset_scale", 1.0))


def split_controls(overrides: dict) -> tuple[dict, Callable | None]:
    """Benchmark overrides → (`--policy.*` config overrides, the control's policy wrapper or None)."""
    config = {k: v for k, v in overrides.items() if k not in CONTROL_KEYS}
    constant = constant_correction_of(overrides)
    shuffle = bool(overrides.get("shuffle_context", False))
    if constant is not None and shuffle:
        raise ValueError("prefflow: run one control at a time (the constant correction or the shuffled context).")
    if constant is not None:
        return config, lambda policy: ConstantCorrection(policy, *constant)
    if shuffle:
        return config, shuffled_context
    return config, None


def constant_offset(scorer_model, pairs) -> list[float]:
    """The mean (human − robot) pair difference of `pairs`' dataset, in the base's normalised action units."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(scorer_model.path / "model"))
    preprocessor, _ = make_prefflow_pre_post_processors(cfg)
    raw = mean_pair_difference(pairs.path / "dataset", cfg.scored_steps)
    return [round(v, 6) for v in normalised_offset(preprocessor, raw)]  # rounded: a stable stage key


def run_constant_correction(bench, task: str, scorer, pairs, report: Callable, out: dict) -> None:
    """The constant correction of `task`: `scorer`'s frozen base plus `pairs`' mean difference, its scale the best of
    `preset.constant_scales` on validation seeds (ties → the smaller scale), reported as method `constant`."""
    p = bench.preset
    offset = constant_offset(scorer, pairs)
    base_mode = {"inference_mode": "base", "action_offset": offset}
    scores = []
    for scale in p.constant_scales:
        res = bench.evaluate(task, scorer, "constant_val", "validation", p.val_episodes,
                             {**base_mode, "action_offset_scale": scale})
        scores.append((res.info["success_rate"], -scale, scale))
    scale = max(scores)[2]  # ties → the smaller scale
    out["constant_correction"] = {"offset": offset, "scale": scale,
                                  "validation": {s: rate for rate, _, s in scores}}
    report("constant", scorer, {**base_mode, "action_offset_scale": scale}, "constant")


def run_controls(bench, task: str, scorer, pairs, lam: float, report: Callable, out: dict) -> None:
    """Evaluate the controls of `task` that its simulator runs (`bench.supported_controls`: the insertion sim both,
    Meta-World the constant correction only); `report(key, model, overrides, label)` records a method's trials."""
    if "constant" in bench.supported_controls:
        run_constant_correction(bench, task, scorer, pairs, report, out)
    if "shuffled_context" in bench.supported_controls:
        report("shuffled_context", scorer, {"guidance.weight": lam, "shuffle_context": True}, "shuffled")
