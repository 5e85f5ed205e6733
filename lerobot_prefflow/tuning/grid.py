"""The grid run over a held-out pairs dataset: paired samples per candidate, one prefix pass per batch."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, ROLE_ANCHOR, ROLE_PAIR, SEED, SOURCE_EPISODE, SOURCE_FRAME
from ..data.windows import pair_seed
from .metrics import MIN_GAP, Candidate, CandidateAccumulator, TuningError, anchor_move, gap_metrics


# ------------------------------------------------------------------------------------------------ held-out rows
@dataclass
class HeldOutRows:
    """The frames of a held-out pairs dataset to evaluate (indices into it) and what each one is."""

    indices: list[int]
    roles: list[float]
    episodes: list[int]
    frames: list[int]
    total_windows: int
    total_anchors: int

    @property
    def n_windows(self) -> int:
        return sum(r == ROLE_PAIR for r in self.roles)

    @property
    def n_anchors(self) -> int:
        return sum(r == ROLE_ANCHOR for r in self.roles)


def select_rows(dataset, max_windows: int | None, seed: int, roles: Sequence[float] = (ROLE_PAIR, ROLE_ANCHOR)) \
        -> HeldOutRows:
    """At most `max_windows` windows and as many anchors (a seeded random choice of each; all when fewer)."""
    columns = dataset.hf_dataset.select_columns([ROLE, SOURCE_EPISODE, SOURCE_FRAME])
    role = np.asarray([float(x) for x in columns[ROLE]])
    episode = np.asarray([int(x) for x in columns[SOURCE_EPISODE]])
    frame = np.asarray([int(x) for x in columns[SOURCE_FRAME]])
    rng = np.random.default_rng(seed)
    chosen: list[int] = []
    totals = {}
    for r in (ROLE_PAIR, ROLE_ANCHOR):
        rows = np.flatnonzero(role == r)
        totals[r] = int(rows.size)
        if r not in roles:
            continue
        if max_windows is not None and rows.size > max_windows:
            rows = np.sort(rng.choice(rows, size=max_windows, replace=False))
        chosen += rows.tolist()
    chosen.sort()
    return HeldOutRows(chosen, [float(role[i]) for i in chosen], [int(episode[i]) for i in chosen],
                       [int(frame[i]) for i in chosen], totals[ROLE_PAIR], totals[ROLE_ANCHOR])


def present(raw: dict, camera_keys: Sequence[str]) -> dict:
    """What lerobot-train hands its preprocessor: uint8 cameras as float in [0, 1] (data/robot_chunks.py)."""
    out = dict(raw)
    for key in camera_keys:
        if key in out and out[key].dtype == torch.uint8:
            out[key] = out[key].to(torch.float32) / 255.0
    return out


def row_noise(raw: dict, seed: int, chunk_size: int, padded_dim: int) -> Tensor:
    """One noise tensor per row: a pair's recorded seed (so λ = 0 reproduces its robot chunk), for an anchor a seed
    from (`seed`, source episode, frame). The same noise for every candidate: the comparison is paired."""
    from ..data.robot_chunks import seeded_noise

    seeds = [int(s) if int(s) >= 0 else pair_seed(seed, int(e), int(f))
             for s, e, f in zip(raw[SEED].reshape(-1), raw[SOURCE_EPISODE].reshape(-1), raw[SOURCE_FRAME].reshape(-1),
                                strict=True)]
    return seeded_noise(seeds, chunk_size, padded_dim)


def pair_scores(scorer, encoded, human: Tensor, robot: Tensor) -> tuple[Tensor, Tensor]:
    """F(s, h) and F(s, r) for rows of one encoded batch, (N,) each."""
    with torch.no_grad():
        context = scorer.project_context(encoded.tokens)
        both = scorer(torch.cat([context, context]), torch.cat([encoded.mask, encoded.mask]),
                      torch.cat([human, robot]).to(context.dtype))
    return both.chunk(2)


class PairScores:
    """Held-out pair accuracy and Bradley–Terry loss (with the scorer's τ), from F(h) and F(r) of each pair."""

    def __init__(self, temperature: float):
        self.temperature = temperature
        self.preferred: list[Tensor] = []
        self.rejected: list[Tensor] = []

    def add(self, preferred: Tensor, rejected: Tensor) -> None:
        self.preferred.append(preferred.detach().float().cpu())
        self.rejected.append(rejected.detach().float().cpu())

    def compute(self) -> dict:
        from ..losses import bradley_terry_loss

        if not self.preferred or not sum(p.numel() for p in self.preferred):
            return {"n_pairs": 0, "pair_accuracy": None, "bt_loss": None, "score_margin": None}
        p, r = torch.cat(self.preferred), torch.cat(self.rejected)
        return {"n_pairs": int(p.numel()), "pair_accuracy": float((p > r).float().mean()),
                "bt_loss": float(bradley_terry_loss(p, r, self.temperature)), "score_margin": float((p - r).mean())}


def _loader(dataset, indices: Sequence[int], batch_size: int):
    return torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, list(indices)), batch_size=batch_size,
                                       shuffle=False, num_workers=0)


def heldout_pair_metrics(policy, preprocessor, dataset, rows: HeldOutRows, batch_size: int = 16,
                         progress: bool = False) -> dict:
    """Pair accuracy and Bradley–Terry loss of a scorer on held-out pairs (its robot chunks as recorded)."""
    from tqdm import tqdm

    k = policy.config.scored_steps
    pairs = [i for i, r in zip(rows.indices, rows.roles, strict=True) if r == ROLE_PAIR]
    scores = PairScores(policy.config.temperature)
    policy.eval()
    for raw in tqdm(_loader(dataset, pairs, batch_size), desc=f"scoring ({policy.config.feature_source})",
                    unit="batch", disable=not progress, dynamic_ncols=True):
        batch = preprocessor(present(raw, dataset.meta.camera_keys))
        with torch.no_grad():
            encoded = policy.backbone.encode(batch)
        scores.add(*pair_scores(policy.scorer, encoded, batch[HUMAN_CHUNK][:, :k].float(),
                                batch[ROBOT_CHUNK][:, :k].float()))
    return scores.compute()


# ------------------------------------------------------------------------------------------------ the grid run
@dataclass
class GridResult:
    candidates: list[Candidate]
    summaries: list[dict]
    typical_gap: float | None  # median ‖h − r‖ over held-out windows, action units
    typical_gap_normalised: float | None
    pair_metrics: dict
    robot_chunk_reproduction: float | None  # max |r(λ=0) − recorded robot chunk|, action units
    n_windows: int
    n_anchors: int


def run_grid(policy, preprocessor, postprocessor, dataset, rows: HeldOutRows, candidates: Sequence[Candidate], *,
             batch_size: int = 16, seed: int = 0, progress: bool = True) -> GridResult:
    """Every candidate at every held-out row, from the same noise per row; one prefix pass per batch.

    `candidates[0]` must be λ = 0 (the base: r). Guidance is the policy's own (`policy.guidance()`: its cap,
    normalisation, guided dims, gradient) with λ and the schedule of each candidate, on the scored window
    [o, o + K), o = `config.scored_offset` (the window the pairs were converted for).
    """
    from tqdm import tqdm

    from ..guidance import GuidanceStats, sample_guided_chunk

    if not candidates or candidates[0].weight != 0:
        raise TuningError("The grid must start with λ = 0 (the base); build it with `make_grid`.")
    cfg, backbone = policy.config, policy.backbone
    k, o, a = cfg.scored_steps, cfg.scored_offset, backbone.action_dim
    steps = cfg.num_inference_steps or backbone.num_inference_steps
    window = slice(o, o + k)
    if o + k > backbone.chunk_size:
        raise TuningError(f"The scored window [{o}, {o + k}) does not fit the base's chunk ({backbone.chunk_size}).")
    for c in candidates:
        try:
            c.schedule.check(steps)
        except ValueError as err:
            raise TuningError(f"`--schedules`: {c.schedule_name}: {err}") from err
    guidance0 = policy.guidance()
    accumulators = [CandidateAccumulator() for _ in candidates]
    scores = PairScores(cfg.temperature)
    gaps, gaps_n, repro = [], [], []
    names = (dataset.meta.features.get("action") or {}).get("names")
    names = names if isinstance(names, list) else None
    policy.eval()
    bar = tqdm(total=len(rows.indices) * len(candidates), desc="prefflow-tune", unit="chunk", disable=not progress,
               dynamic_ncols=True)
    done = 0
    try:
        for raw in _loader(dataset, rows.indices, batch_size):
            n = raw[ROLE].shape[0]
            states = [{"episode": rows.episodes[done + i], "frame": rows.frames[done + i],
                       "role": "window" if rows.roles[done + i] == ROLE_PAIR else "anchor"} for i in range(n)]
            done += n
            role = raw[ROLE].reshape(-1).float()
            pairs, anchors = role == ROLE_PAIR, role == ROLE_ANCHOR  # CPU masks
            batch = preprocessor(present(raw, dataset.meta.camera_keys))
            with torch.no_grad():
                encoded = backbone.encode(batch)
            noise = row_noise(raw, seed, backbone.chunk_size, backbone.padded_action_dim).to(backbone.device)
            human_n = batch[HUMAN_CHUNK][:, :k].float().cpu()
            if pairs.any():
                dev = encoded.tokens.device
                scores.add(*pair_scores(policy.scorer, _rows(encoded, pairs), human_n[pairs].to(dev),
                                        batch[ROBOT_CHUNK][:, :k].float().to(dev)[pairs.to(dev)]))

            def sample(cand: Candidate, stats: GuidanceStats | None = None) -> Tensor:
                guidance = dataclasses.replace(guidance0, weight=float(cand.weight), schedule=cand.schedule)
                return sample_guided_chunk(backbone, encoded, policy.scorer, guidance, noise=noise.clone(),
                                           num_steps=steps, stats=stats, offset=o)[:, :, :a].float()

            base = sample(candidates[0])  # r: the base's own sampler, bit for bit
            base_units, base = _units(postprocessor, base), base.cpu()
            bar.update(n)
            for acc, cand in zip(accumulators, candidates, strict=True):
                if cand.weight == 0:
                    chunk, units, stats = base, base_units, GuidanceStats()
                else:
                    stats = GuidanceStats()
                    chunk = sample(cand, stats)
                    units, chunk = _units(postprocessor, chunk), chunk.cpu()
                    bar.update(n)
                if pairs.any():
                    acc.add_windows(gap_metrics(base[:, window][pairs], human_n[pairs], chunk[:, window][pairs]))
                if anchors.any():
                    acc.add_anchors(anchor_move(base_units[:, window][anchors], units[:, window][anchors]))
                moves = (units - base_units).abs()
                guided = sum(int(torch.isfinite(g).sum()) for g in stats.grad_norms)
                acc.add_safety(moves[:, window], moves, states, stats.clipped_steps, guided, stats.non_finite_steps)
            if pairs.any():
                human_units = raw[HUMAN_CHUNK][:, :k].float()
                gaps.append((human_units - base_units[:, window]).flatten(1).norm(dim=1)[pairs])
                gaps_n.append((human_n - base[:, window]).flatten(1).norm(dim=1)[pairs])
                recorded = raw[ROBOT_CHUNK][:, :k].float()
                repro.append(float((recorded - base_units[:, window])[pairs].abs().max()))
    finally:
        bar.close()
    gaps_all = torch.cat(gaps).numpy() if gaps else np.zeros(0)
    gaps_n_all = torch.cat(gaps_n).numpy() if gaps_n else np.zeros(0)
    valid = gaps_n_all > MIN_GAP
    typical = float(np.median(gaps_all[valid])) if valid.any() else None
    typical_n = float(np.median(gaps_n_all[valid])) if valid.any() else None
    capped = guidance0.max_norm is not None
    return GridResult(list(candidates), [acc.summary(names, capped) for acc in accumulators], typical, typical_n,
                      scores.compute(), max(repro) if repro else None, rows.n_windows, rows.n_anchors)


def _rows(encoded, mask: Tensor):
    """The rows of an EncodedObservation that the scorer reads (tokens and mask only)."""
    from ..backbones.protocol import EncodedObservation

    m = mask.to(encoded.tokens.device)
    return EncodedObservation(encoded.tokens[m], encoded.mask[m], None)


def _units(postprocessor, chunk: Tensor) -> Tensor:
    """A normalised (B, H, A) chunk in action units (the base's own unnormaliser), on the CPU."""
    with torch.no_grad():
        return torch.as_tensor(postprocessor(chunk.clone())).float().cpu()
