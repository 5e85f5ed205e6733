"""Table IV's controls, which tell a state-aware scorer from a state-independent push.

- *Constant correction*: the frozen base plus one offset on every action, the mean (human − robot) action
  difference over a pairs dataset, scaled; no scorer, no observation. `mean_pair_difference` computes it,
  `normalised_offset` maps it into the base's normalised action units, and `offset_actions` is what
  `PrefflowConfig.action_offset` / `action_offset_scale` do to every chunk.
- *Shuffled context*: the trained scorer guides with another episode's conditioning features
  (`PrefflowConfig.shuffle_context`, `ContextShuffle`), so its correction can no longer follow the state.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch import Tensor

from .backbones.protocol import EncodedObservation
from .data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, ROLE_PAIR


def offset_actions(chunk: Tensor, offset: list[float] | None, scale: float = 1.0) -> Tensor:
    """`chunk` (B, H, A) with `scale · offset` (A,) added to every action; unchanged when `offset` is None."""
    if offset is None:
        return chunk
    return chunk + scale * torch.as_tensor(offset, dtype=chunk.dtype, device=chunk.device)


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
            raise ValueError("prefflow: `shuffle_context` gives each episode another episode's features, so it needs "
                             "batches of ≥ 2 episodes; evaluate with a batch size ≥ 2 (prefflow-bench's "
                             "eval_batch_size, `lerobot-eval --eval.batch_size`).")
        bank_tokens, bank_mask = self._bank
        if bank_tokens.shape[1:] != tokens.shape[1:]:
            raise ValueError(f"prefflow: `shuffle_context` kept features of shape {tuple(bank_tokens.shape[1:])} "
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
    import numpy as np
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

    from .policies.prefflow.processor_prefflow import ChunkNormalizerProcessorStep

    steps = [s for s in preprocessor.steps if isinstance(s, ChunkNormalizerProcessorStep)]
    if not steps:
        raise ValueError("the preprocessor has no prefflow chunk normaliser: pass the preprocessor of a prefflow "
                         "policy (`make_prefflow_pre_post_processors`).")
    raw = torch.stack([torch.zeros_like(raw_offset), raw_offset])[None]  # (1, 2, A): a chunk of 0 and the offset
    out = steps[0]({TransitionKey.OBSERVATION: {HUMAN_CHUNK: raw}})[TransitionKey.OBSERVATION][HUMAN_CHUNK]
    return (out[0, 1] - out[0, 0]).tolist()
