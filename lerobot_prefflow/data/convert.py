"""`prefflow-pairs`: turn takeover recordings (+ expert demos) into the pairs dataset `prefflow` trains on.

    prefflow-pairs --takeovers.repo_id=<user/rollout_x> [--takeovers.root=DIR] \\
        --demos.repo_id=<user/demos> [--demos.root=DIR] \\
        --policy.path=<the frozen pi05 the takeovers were recorded with> \\
        --output.repo_id=<user/pairs_x> [--output.root=DIR] [--output.push_to_hub=true] [--k=10] [--seed=0]

Several processes (`accelerate launch [--cpu] --num_processes N -m lerobot_prefflow.data.convert ...`) each sample
the robot chunks of a shard of the takeover episodes; the main process then writes the one output dataset. Each
finished episode is kept in a work folder next to the output (`.<name>.prefflow-work`), so `--resume` after a kill
skips it; the output folder itself only appears, complete, at the very end. See docs/pairs.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import signal
import string
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .schema import (
    HUMAN_CHUNK,
    ROBOT_CHUNK,
    ROLE,
    ROLE_ANCHOR,
    ROLE_PAIR,
    SEED,
    SOURCE_EPISODE,
    SOURCE_FRAME,
    pair_features,
)
from .windows import (
    Segment,
    anchor_starts,
    chunk_at,
    format_histogram,
    intervention_mask,
    pair_seed,
    segment_windows,
    takeover_segments,
)

logger = logging.getLogger("prefflow-pairs")

# lerobot-rollout's DAgger strategy (rollout/context.py) and HIL-SERL's replay buffer (rl/buffer.py).
KNOWN_INTERVENTION_KEYS = ("intervention", "complementary_info.is_intervention")
WORK_FORMAT = 1
KILL_AFTER_ENV = "PREFFLOW_PAIRS_KILL_AFTER_UNITS"  # test hook: SIGKILL this process after N finished episodes
CARD_TEMPLATE = "pairs_dataset_card.md"


# ---------------------------------------------------------------------------------------------------------------
# Configuration (draccus: --takeovers.repo_id=... --policy.path=... --output.root=...)
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class TakeoverArgs:
    # Hub id (or any `user/name` label for a local dataset) of the takeover recordings.
    repo_id: str | None = None
    # Local folder of the dataset (read from there; the Hub is contacted only if it is missing).
    root: str | None = None
    revision: str | None = None
    # Only these source episodes (default: all).
    episodes: list[int] | None = None
    # Per-frame takeover flag. Default: `intervention` (lerobot-rollout DAgger) or
    # `complementary_info.is_intervention` (HIL-SERL), whichever the dataset has.
    intervention_key: str | None = None


@dataclass
class DemoArgs:
    # Expert demonstrations whose frames become zero-gradient anchors (optional).
    repo_id: str | None = None
    root: str | None = None
    revision: str | None = None
    episodes: list[int] | None = None
    # Keep every `stride`-th frame with a complete K-step chunk.
    stride: int = 1


@dataclass
class PolicyArgs:
    # The frozen base (pi05 family): a `pretrained_model` folder or a Hub id. The same base the scorer guides.
    path: str | None = None
    revision: str | None = None
    # Default: this process's accelerate device (cuda:<local rank>, or cpu).
    device: str | None = None
    # Windows per forward pass. Batches are formed per episode, in window order, so results do not depend on
    # sharding or resume; changing it may change robot chunks in the last float bits.
    batch_size: int = 16
    # The control rate the base runs at (checked against the datasets). Default: the base's train_config env fps.
    fps: int | None = None


@dataclass
class OutputArgs:
    repo_id: str | None = None
    # Default: $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None
    push_to_hub: bool = False
    private: bool = False
    # Store cameras as video (default: as the takeover dataset does).
    use_videos: bool | None = None
    license: str = "apache-2.0"


@dataclass
class PairsConfig:
    takeovers: TakeoverArgs = field(default_factory=TakeoverArgs)
    demos: DemoArgs = field(default_factory=DemoArgs)
    policy: PolicyArgs = field(default_factory=PolicyArgs)
    output: OutputArgs = field(default_factory=OutputArgs)
    # K: window length = the number of scored action steps (the scorer's `scored_steps`).
    k: int = 10
    # Window stride inside a takeover segment.
    stride: int = 1
    # Base seed of the robot chunks' noise; each pair's seed derives from (seed, episode, frame).
    seed: int = 0
    # Continue an interrupted conversion (finished episodes are kept in the work folder).
    resume: bool = False
    # Replace an existing output (and discard an interrupted conversion's work folder).
    overwrite: bool = False
    # Show tqdm progress bars (with ETA) while sampling robot chunks and writing the dataset.
    progress: bool = True


class PairsError(RuntimeError):
    """A user-facing problem with the inputs or the output location."""


# ---------------------------------------------------------------------------------------------------------------
# Distributed helpers (accelerate when launched with it; plain single process otherwise)
# ---------------------------------------------------------------------------------------------------------------
class _Dist:
    def __init__(self):
        self.state = None
        self.rank, self.world = 0, 1
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            from accelerate import PartialState

            self.state = PartialState()
            self.rank, self.world = self.state.process_index, self.state.num_processes

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def device(self) -> str:
        if self.state is not None:
            return str(self.state.device)
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def barrier(self) -> None:
        if self.state is not None:
            self.state.wait_for_everyone()


# ---------------------------------------------------------------------------------------------------------------
# Reading the sources
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class EpisodeRows:
    episode: int
    rows: np.ndarray  # positions in the (possibly episode-filtered) hf_dataset, in frame order
    frames: np.ndarray  # frame_index of each row
    actions: np.ndarray  # (T, A) float32
    flags: np.ndarray | None = None  # (T,) bool, takeovers only


class Source:
    """One input dataset, opened read-only as lerobot-train opens it (`return_uint8=True`)."""

    def __init__(self, args, what: str, intervention_key: str | None = None, needs_flag: bool = False):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.what = what
        self.repo_id = args.repo_id
        self.args = args
        try:
            self.ds = LeRobotDataset(args.repo_id, root=args.root, revision=args.revision, episodes=args.episodes,
                                     return_uint8=True)
        except Exception as err:  # noqa: BLE001
            where = f"root={args.root}" if args.root else "the Hub / $HF_LEROBOT_HOME"
            raise PairsError(f"Cannot open the {what} dataset `{args.repo_id}` ({where}): {err}") from err
        self.meta = self.ds.meta
        self.features = self.meta.features
        self.fps = int(self.meta.fps)
        self.root = Path(self.ds.root)
        self.flag_key = self._find_flag_key(intervention_key) if needs_flag else None
        self.episodes = self._read_episodes()

    def _find_flag_key(self, requested: str | None) -> str:
        keys = sorted(self.features)
        if requested:
            if requested not in self.features:
                raise PairsError(f"The {self.what} dataset `{self.repo_id}` has no `{requested}` column. Its "
                                 f"columns are: {', '.join(keys)}.")
            return requested
        for key in KNOWN_INTERVENTION_KEYS:
            if key in self.features:
                return key
        raise PairsError(
            f"The {self.what} dataset `{self.repo_id}` has no per-frame takeover flag: none of "
            f"{', '.join(KNOWN_INTERVENTION_KEYS)} (lerobot-rollout DAgger / HIL-SERL). Its columns are: "
            f"{', '.join(keys)}. Name the column that is true on human frames with "
            "`--takeovers.intervention_key=<column>`."
        )

    def _read_episodes(self) -> list[EpisodeRows]:
        import torch

        cols = ["episode_index", "frame_index", "action"] + ([self.flag_key] if self.flag_key else [])
        table = self.ds.hf_dataset.select_columns(cols)[:]

        def arr(col):
            values = table[col]
            if values and isinstance(values[0], torch.Tensor):
                return torch.stack(values).numpy()
            return np.asarray(values)

        ep = arr("episode_index").reshape(-1).astype(np.int64)
        fr = arr("frame_index").reshape(-1).astype(np.int64)
        actions = arr("action").astype(np.float32)
        flags = intervention_mask(arr(self.flag_key)) if self.flag_key else None
        out = []
        for e in np.unique(ep):
            rows = np.flatnonzero(ep == e)
            rows = rows[np.argsort(fr[rows], kind="stable")]
            frames = fr[rows]
            if not np.array_equal(frames, np.arange(len(frames))):
                raise PairsError(f"Episode {int(e)} of `{self.repo_id}` has non-contiguous frame indices; the "
                                 "dataset is damaged (re-record or repair it with lerobot-edit-dataset).")
            out.append(EpisodeRows(int(e), rows, frames, actions[rows], flags[rows] if flags is not None else None))
        return out

    def item(self, row: int, episode: int, frame: int) -> dict:
        try:
            return self.ds[int(row)]
        except Exception as err:  # noqa: BLE001
            raise PairsError(f"Cannot read frame {frame} of episode {episode} of the {self.what} dataset "
                             f"`{self.repo_id}` ({self.root}): {type(err).__name__}: {err}") from err

    def describe(self) -> dict:
        return {"repo_id": self.repo_id, "root": str(self.root), "revision": self.args.revision,
                "episodes": self.args.episodes, "total_episodes": int(self.meta.total_episodes),
                "total_frames": int(self.meta.total_frames), "fps": self.fps,
                "codebase_version": self.meta.info.get("codebase_version")}


# ---------------------------------------------------------------------------------------------------------------
# Planning
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class Unit:
    """One takeover episode with ≥ 1 window: the unit of sharding and resume."""

    episode: int
    starts: list[int]

    @property
    def name(self) -> str:
        return f"takeover_ep{self.episode:06d}"


@dataclass
class Plan:
    units: list[Unit]
    segments: dict[int, list[Segment]]
    anchors: dict[int, list[int]]
    stats: dict


def make_plan(takeovers: Source, demos: Source | None, k: int, stride: int, demo_stride: int) -> Plan:
    units, segments = [], {}
    n_corr_only = n_mixed = n_autonomous = 0
    short = []
    for ep in takeovers.episodes:
        segs = takeover_segments(ep.flags)
        segments[ep.episode] = segs
        if not segs:
            n_autonomous += 1
        elif len(segs) == 1 and segs[0].length == len(ep.flags):
            n_corr_only += 1
        else:
            n_mixed += 1
        starts = [w for s in segs for w in segment_windows(s, k, stride)]
        short += [s for s in segs if s.length < k]
        if starts:
            units.append(Unit(ep.episode, starts))
    anchors = {}
    demo_short = 0
    if demos is not None:
        for ep in demos.episodes:
            a = anchor_starts(len(ep.frames), k, demo_stride)
            if a:
                anchors[ep.episode] = a
            else:
                demo_short += 1
    lengths = [s.length for segs in segments.values() for s in segs]
    stats = {
        "takeover_episodes": len(takeovers.episodes), "corrections_only_episodes": n_corr_only,
        "mixed_episodes": n_mixed, "episodes_without_takeover": n_autonomous,
        "episodes_with_pairs": len(units), "segments": len(lengths), "segment_lengths": lengths,
        "takeover_frames": int(sum(lengths)), "windows": sum(len(u.starts) for u in units),
        "segments_shorter_than_k": len(short), "frames_in_short_segments": int(sum(s.length for s in short)),
        "demo_episodes": len(demos.episodes) if demos is not None else 0,
        "demo_episodes_with_anchors": len(anchors), "demo_episodes_shorter_than_k": demo_short,
        "anchors": sum(len(a) for a in anchors.values()),
    }
    return Plan(units, segments, anchors, stats)


def _fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------------------------
# Work folder (per-episode results, atomic writes)
# ---------------------------------------------------------------------------------------------------------------
def _atomic_save_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _unit_file(work: Path, unit: Unit) -> Path:
    return work / "units" / f"{unit.name}.npz"


def _load_unit(work: Path, unit: Unit) -> dict | None:
    path = _unit_file(work, unit)
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            data = {key: z[key] for key in z.files}
    except Exception:  # noqa: BLE001 - a torn file is redone
        return None
    if list(data.get("starts", [])) != list(unit.starts):
        return None
    return data


def sample_units(cfg: PairsConfig, takeovers: Source, units: Sequence[Unit], work: Path, sampler, cameras,
                 rank: int, progress: bool) -> dict:
    """Sample the robot chunks of `units` (this process's shard) and save one file per episode."""
    from tqdm import tqdm

    by_episode = {ep.episode: ep for ep in takeovers.episodes}
    todo = [u for u in units if _load_unit(work, u) is None]
    total = sum(len(u.starts) for u in todo)
    kill_after = int(os.environ.get(KILL_AFTER_ENV, "0") or 0)
    bar = tqdm(total=total, desc=f"robot chunks [process {rank}]", unit="win", position=rank, disable=not progress,
               dynamic_ncols=True, leave=True)
    t0 = time.perf_counter()
    done_units = 0
    for unit in todo:
        ep = by_episode[unit.episode]
        seeds = np.array([pair_seed(cfg.seed, unit.episode, s) for s in unit.starts], dtype=np.int64)
        robot = np.zeros((len(unit.starts), cfg.k, sampler.action_dim), dtype=np.float32)
        human = np.stack([chunk_at(ep.actions, s, cfg.k) for s in unit.starts])
        bs = max(1, int(cfg.policy.batch_size))
        for b0 in range(0, len(unit.starts), bs):
            starts = unit.starts[b0:b0 + bs]
            items = [takeovers.item(ep.rows[s], unit.episode, s) for s in starts]
            robot[b0:b0 + len(starts)] = sampler.sample(items, seeds[b0:b0 + len(starts)], cfg.k, cameras)
            bar.update(len(starts))
        _atomic_save_npz(_unit_file(work, unit), starts=np.asarray(unit.starts, dtype=np.int64), seeds=seeds,
                         human=human, robot=robot)
        done_units += 1
        if kill_after and done_units >= kill_after:
            bar.close()
            os.kill(os.getpid(), signal.SIGKILL)
    bar.close()
    return {"windows_sampled": total, "sampling_s": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------------------------------
# Writing the output dataset
# ---------------------------------------------------------------------------------------------------------------
def output_features(takeovers: Source, cameras: Sequence[str], k: int, action_dim: int, use_videos: bool) -> dict:
    feats = {}
    for cam in cameras:
        src = takeovers.features[cam]
        feats[cam] = {"dtype": "video" if use_videos else "image", "shape": tuple(src["shape"]),
                      "names": src.get("names")}
    for key in ("observation.state", "action"):
        if key in takeovers.features:
            src = takeovers.features[key]
            feats[key] = {"dtype": src["dtype"], "shape": tuple(src["shape"]), "names": src.get("names")}
    feats.update(pair_features(k, action_dim))
    return feats


def _to_hwc_uint8(value) -> np.ndarray:
    import torch

    t = value if isinstance(value, torch.Tensor) else torch.as_tensor(np.asarray(value))
    if t.dtype != torch.uint8:
        t = (t.float().clamp(0, 1) * 255.0).round().to(torch.uint8)
    if t.ndim == 3 and t.shape[0] in (1, 3) and t.shape[-1] not in (1, 3):
        t = t.permute(1, 2, 0)
    return t.contiguous().numpy()


def _frame(item: dict, cameras, features: dict, human: np.ndarray, robot: np.ndarray, role: float, seed: int,
           episode: int, frame: int) -> dict:
    row = {cam: _to_hwc_uint8(item[cam]) for cam in cameras}
    for key in ("observation.state", "action"):
        if key in features:
            row[key] = np.asarray(item[key], dtype=np.float32).reshape(features[key]["shape"])
    row.update({
        HUMAN_CHUNK: human.astype(np.float32), ROBOT_CHUNK: robot.astype(np.float32),
        ROLE: np.array([role], dtype=np.float32), SEED: np.array([seed], dtype=np.int64),
        SOURCE_EPISODE: np.array([episode], dtype=np.int64), SOURCE_FRAME: np.array([frame], dtype=np.int64),
        "task": str(item.get("task", "")),
    })
    return row


@contextlib.contextmanager
def _single_frame_stats_fix():
    """LeRobot 0.6.1's `get_feature_stats` reduces an (N, K, A) feature to (A,) stats when N ≥ 2 but keeps
    (K, A) when N = 1, so a 1-frame episode (a takeover segment of exactly K frames) breaks `aggregate_stats`.
    While writing, stats of such an episode are computed on its frame taken twice: same min/max/mean/std/quantiles,
    the shapes of the N ≥ 2 path; the count stays 1."""
    import lerobot.datasets.dataset_writer as writer_mod

    original = writer_mod.compute_episode_stats

    def patched(episode_data, features, *args, **kwargs):
        data = dict(episode_data)
        fixed = []
        for key, value in data.items():
            ft = features.get(key, {})
            if ft.get("dtype") not in ("image", "video", "string", "language") and isinstance(value, np.ndarray) \
                    and value.ndim > 2 and value.shape[0] == 1:
                data[key] = np.concatenate([value, value])
                fixed.append(key)
        stats = original(data, features, *args, **kwargs)
        for key in fixed:
            stats[key]["count"] = np.array([1])
        return stats

    writer_mod.compute_episode_stats = patched
    try:
        yield
    finally:
        writer_mod.compute_episode_stats = original


def write_output(cfg: PairsConfig, takeovers: Source, demos: Source | None, plan: Plan, work: Path, cameras,
                 action_dim: int, progress: bool) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    use_videos = cfg.output.use_videos
    if use_videos is None:
        use_videos = any(takeovers.features[c]["dtype"] == "video" for c in cameras)
    features = output_features(takeovers, cameras, cfg.k, action_dim, use_videos)
    dest = work / "dataset"
    if dest.exists():
        shutil.rmtree(dest)  # a merge that was interrupted: rebuilt from the per-episode results
    ds = LeRobotDataset.create(cfg.output.repo_id, takeovers.fps, features, root=dest,
                               robot_type=takeovers.meta.robot_type, use_videos=use_videos)
    total = plan.stats["windows"] + plan.stats["anchors"]
    bar = tqdm(total=total, desc="writing pairs dataset", unit="frame", disable=not progress, dynamic_ncols=True)
    by_episode = {ep.episode: ep for ep in takeovers.episodes}
    with _single_frame_stats_fix():
        try:
            _write_episodes(cfg, takeovers, demos, plan, work, cameras, action_dim, features, ds, bar, by_episode)
        except BaseException:
            bar.close()
            with contextlib.suppress(Exception):
                ds.finalize()
            raise
        bar.close()
        ds.finalize()
    return dest


def _write_episodes(cfg, takeovers, demos, plan, work, cameras, action_dim, features, ds, bar, by_episode):
    for unit in plan.units:
        data = _load_unit(work, unit)
        if data is None:
            raise PairsError(f"The robot chunks of takeover episode {unit.episode} are missing from {work}; "
                             "re-run with --resume.")
        ep = by_episode[unit.episode]
        for i, s in enumerate(unit.starts):
            item = takeovers.item(ep.rows[s], unit.episode, s)
            ds.add_frame(_frame(item, cameras, features, data["human"][i], data["robot"][i], ROLE_PAIR,
                                int(data["seeds"][i]), unit.episode, s))
            bar.update(1)
        ds.save_episode()
    if demos is not None:
        demo_eps = {ep.episode: ep for ep in demos.episodes}
        zeros = np.zeros((cfg.k, action_dim), dtype=np.float32)
        for episode, starts in plan.anchors.items():
            ep = demo_eps[episode]
            for s in starts:
                item = demos.item(ep.rows[s], episode, s)
                ds.add_frame(_frame(item, cameras, features, chunk_at(ep.actions, s, cfg.k), zeros,
                                    ROLE_ANCHOR, -1, episode, s))
                bar.update(1)
            ds.save_episode()


def render_card(values: dict) -> str:
    template = (Path(__file__).resolve().parents[2] / "hub_cards" / CARD_TEMPLATE)
    text = template.read_text() if template.is_file() else _FALLBACK_CARD
    return string.Template(text).safe_substitute({k: str(v) for k, v in values.items()})


_FALLBACK_CARD = """---
license: $license
tags: [LeRobot, prefflow, preference-pairs]
---
# $repo_id

PreferenceFlow pairs for base `$base_path` ($base_fingerprint), K = $k: $pairs pairs, $anchors anchors.
"""


def card_values(cfg: PairsConfig, takeovers: Source, demos: Source | None, plan: Plan, base: dict, use_videos,
                total_episodes: int) -> dict:
    s = plan.stats
    return {
        "repo_id": cfg.output.repo_id, "license": cfg.output.license, "k": cfg.k, "stride": cfg.stride,
        "seed": cfg.seed, "batch_size": cfg.policy.batch_size, "pairs": s["windows"], "anchors": s["anchors"],
        "episodes": total_episodes, "pair_episodes": s["episodes_with_pairs"],
        "anchor_episodes": s["demo_episodes_with_anchors"], "segments": s["segments"],
        "takeover_frames": s["takeover_frames"], "short_segments": s["segments_shorter_than_k"],
        "takeovers_repo_id": takeovers.repo_id, "takeovers_revision": takeovers.args.revision or "main",
        "takeovers_episodes": s["takeover_episodes"], "intervention_key": takeovers.flag_key,
        "demos_repo_id": demos.repo_id if demos else "(none)",
        "demos_revision": (demos.args.revision or "main") if demos else "-", "demos_stride": cfg.demos.stride,
        "demos_episodes": s["demo_episodes"], "base_path": base["path"], "base_revision": base["revision"] or "main",
        "base_type": base["type"], "base_fingerprint": base["fingerprint"], "fps": takeovers.fps,
        "cameras": ", ".join(f"`{c}`" for c in base["cameras"]), "action_dim": base["action_dim"],
        "storage": "video" if use_videos else "image",
    }


def push_to_hub(root: Path, repo_id: str, private: bool, api=None) -> str:
    """Upload the finished dataset folder as a LeRobot v3 dataset repo (tagged with LeRobot's codebase version)."""
    from huggingface_hub import HfApi
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    api = api or HfApi()
    api.create_repo(repo_id=repo_id, repo_type="dataset", private=private, exist_ok=True)
    api.upload_folder(repo_id=repo_id, folder_path=str(root), repo_type="dataset", ignore_patterns=["images/"],
                      commit_message="prefflow-pairs: preference pairs dataset")
    api.create_tag(repo_id=repo_id, tag=CODEBASE_VERSION, repo_type="dataset", exist_ok=True)
    return f"https://huggingface.co/datasets/{repo_id}"


def _install(src: Path, dest: Path) -> None:
    """Move the finished dataset into place; an existing `dest` (--overwrite) is replaced only now."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        trash = dest.parent / f".{dest.name}.old-{os.getpid()}"
        dest.rename(trash)
        src.rename(dest)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        src.rename(dest)


# ---------------------------------------------------------------------------------------------------------------
# Summary
# ---------------------------------------------------------------------------------------------------------------
def summary_table(stats: dict, k: int) -> str:
    rows = [
        ("takeover episodes", stats["takeover_episodes"]),
        ("  corrections-only", stats["corrections_only_episodes"]),
        ("  mixed (autonomous + takeover)", stats["mixed_episodes"]),
        ("  without any takeover frame", stats["episodes_without_takeover"]),
        ("takeover segments", stats["segments"]),
        ("takeover frames", stats["takeover_frames"]),
        (f"windows (K={k})", stats["windows"]),
        ("pairs written", stats.get("pairs_written", stats["windows"])),
        ("demo episodes", stats["demo_episodes"]),
        ("anchors written", stats.get("anchors_written", stats["anchors"])),
        ("output episodes", stats.get("output_episodes", "-")),
        ("skipped: segments shorter than K", f"{stats['segments_shorter_than_k']} "
                                              f"({stats['frames_in_short_segments']} frames)"),
        ("skipped: episodes without takeover", stats["episodes_without_takeover"]),
        ("skipped: demo episodes shorter than K", stats["demo_episodes_shorter_than_k"]),
    ]
    if "windows_sampled" in stats:
        rate = f", {stats['windows_per_s']:.1f} windows/s" if stats["windows_sampled"] else ""
        rows.append(("robot-chunk sampling", f"{stats['windows_sampled']} windows in {stats['sampling_s']:.1f} s"
                                             f"{rate} (main process; others sample their shards in parallel)"))
    width = max(len(r[0]) for r in rows)
    lines = ["", "prefflow-pairs summary", "-" * (width + 14)]
    lines += [f"{name:<{width}}  {value}" for name, value in rows]
    lines += ["segment-length histogram:", format_histogram(stats["segment_lengths"], k), ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------------------------
def _validate_args(cfg: PairsConfig) -> None:
    if not cfg.takeovers.repo_id:
        raise PairsError("Name the takeover recordings: `--takeovers.repo_id=<user/rollout_x>` "
                         "[`--takeovers.root=<folder>`].")
    if not cfg.policy.path:
        raise PairsError("Name the frozen base the pairs are for: `--policy.path=<pi05 pretrained_model folder or "
                         "Hub id>` (the same base you pass to lerobot-train as `--policy.base_path`).")
    if not cfg.output.repo_id:
        raise PairsError("Name the output dataset: `--output.repo_id=<user/pairs_x>` [`--output.root=<folder>`].")
    if cfg.k <= 0 or cfg.stride <= 0 or cfg.demos.stride <= 0 or cfg.policy.batch_size <= 0:
        raise PairsError("`--k`, `--stride`, `--demos.stride` and `--policy.batch_size` must be > 0.")
    if cfg.resume and cfg.overwrite:
        raise PairsError("Pass either `--resume` (continue) or `--overwrite` (start over), not both.")


def output_paths(cfg: PairsConfig) -> tuple[Path, Path]:
    if cfg.output.root:
        root = Path(cfg.output.root).expanduser().resolve()
    else:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        root = (HF_LEROBOT_HOME / cfg.output.repo_id).resolve()
    return root, root.parent / f".{root.name}.prefflow-work"


def _check_output_location(cfg: PairsConfig, root: Path, work: Path, inputs: Sequence[Path]) -> bool:
    """Returns True when the output already exists complete and --resume was given (nothing to do)."""
    for src in inputs:
        if root == src or src in root.parents or root in src.parents:
            raise PairsError(f"The output {root} overlaps the input dataset {src}; inputs are never modified, "
                             "choose another `--output.root`.")
    if root.exists() and not cfg.overwrite:
        if cfg.resume and (root / "meta" / "info.json").is_file() and not work.exists():
            return True
        if not cfg.resume:
            raise PairsError(f"The output {root} already exists. Pass `--overwrite=true` to replace it, "
                             "`--resume=true` to finish an interrupted conversion, or choose another `--output.root`.")
    if work.exists() and not (cfg.resume or cfg.overwrite):
        raise PairsError(f"An interrupted conversion left {work}. Pass `--resume=true` to continue it (finished "
                         "episodes are kept) or `--overwrite=true` to start over.")
    return False


def run(cfg: PairsConfig) -> dict:
    _validate_args(cfg)
    dist = _Dist()
    root, work = output_paths(cfg)

    takeovers = Source(cfg.takeovers, "takeover", cfg.takeovers.intervention_key, needs_flag=True)
    demos = Source(cfg.demos, "demo") if cfg.demos.repo_id else None
    inputs = [takeovers.root] + ([demos.root] if demos else [])
    if _check_output_location(cfg, root.resolve(), work, [p.resolve() for p in inputs]):
        print(f"{root} is already complete; nothing to resume.")
        return {"output": str(root), "already_complete": True}

    plan = make_plan(takeovers, demos, cfg.k, cfg.stride, cfg.demos.stride)
    if plan.stats["windows"] == 0:
        raise PairsError(
            f"No complete window of K={cfg.k} consecutive takeover frames in `{takeovers.repo_id}` "
            f"({plan.stats['segments']} segments, flag `{takeovers.flag_key}`). Segment-length histogram:\n"
            f"{format_histogram(plan.stats['segment_lengths'], cfg.k)}\n"
            "Lower `--k` (and train with `--policy.scored_steps` ≤ K) or record longer takeovers."
        )

    from .robot_chunks import RobotChunkSampler, base_fps, check_base_compatible, describe_base

    sampler = RobotChunkSampler(cfg.policy.path, cfg.policy.revision, device=cfg.policy.device or dist.device)
    expected_fps = cfg.policy.fps or base_fps(sampler.resolved)
    cameras = check_base_compatible(sampler.config, takeovers.features, takeovers.fps,
                                    f"The takeover dataset `{takeovers.repo_id}`", expected_fps)
    if demos is not None:
        check_base_compatible(sampler.config, demos.features, demos.fps, f"The demo dataset `{demos.repo_id}`",
                              expected_fps or takeovers.fps)
        for key in [*cameras, "observation.state", "action"]:
            a, b = takeovers.features.get(key), demos.features.get(key)
            if a and b and tuple(a["shape"]) != tuple(b["shape"]):
                raise PairsError(f"`{key}` has shape {tuple(a['shape'])} in the takeovers but {tuple(b['shape'])} "
                                 "in the demos; they go into one dataset, so record them alike.")
    base = {**describe_base(sampler), "cameras": cameras}
    plan_record = {
        "format": WORK_FORMAT, "k": cfg.k, "stride": cfg.stride, "seed": cfg.seed,
        "batch_size": cfg.policy.batch_size, "intervention_key": takeovers.flag_key,
        "takeovers": takeovers.describe(), "demos": demos.describe() if demos else None,
        "demos_stride": cfg.demos.stride, "base": {k: base[k] for k in ("path", "revision", "fingerprint")},
        "output_repo_id": cfg.output.repo_id, "use_videos": cfg.output.use_videos,
        "units": [[u.episode, len(u.starts)] for u in plan.units],
    }
    plan_id = _fingerprint(plan_record)

    # Set up the work folder (main process), then everybody checks it is the same conversion.
    if dist.is_main:
        if work.exists() and cfg.overwrite:
            shutil.rmtree(work)
        (work / "units").mkdir(parents=True, exist_ok=True)
        plan_file = work / "plan.json"
        if plan_file.is_file():
            old = json.loads(plan_file.read_text())
            if old.get("plan_id") != plan_id:
                diff = [k for k in plan_record if old.get("plan", {}).get(k) != plan_record[k]]
                raise PairsError(f"`--resume`: {work} belongs to a conversion with different settings ({', '.join(diff)}"
                                 "). Re-run with the same arguments, or pass `--overwrite=true` to start over.")
        else:
            tmp = plan_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"plan_id": plan_id, "plan": plan_record}, indent=1, default=str))
            os.replace(tmp, plan_file)
    dist.barrier()

    shard = plan.units[dist.rank::dist.world]
    progress = cfg.progress
    timing = sample_units(cfg, takeovers, shard, work, sampler, cameras, dist.rank, progress)
    dist.barrier()
    if not dist.is_main:
        return {"rank": dist.rank, **timing}

    del sampler
    dest = write_output(cfg, takeovers, demos, plan, work, cameras, base["action_dim"], progress)
    use_videos = cfg.output.use_videos
    if use_videos is None:
        use_videos = any(takeovers.features[c]["dtype"] == "video" for c in cameras)
    n_out = len(plan.units) + len(plan.anchors)
    (dest / "README.md").write_text(render_card(card_values(cfg, takeovers, demos, plan, base, use_videos, n_out)))
    stats = dict(plan.stats)
    stats.update({"pairs_written": stats["windows"], "anchors_written": stats["anchors"], "output_episodes": n_out})
    stats["windows_sampled"], stats["sampling_s"] = timing["windows_sampled"], timing["sampling_s"]
    stats["windows_per_s"] = timing["windows_sampled"] / max(timing["sampling_s"], 1e-9)
    (dest / "meta" / "prefflow_pairs.json").write_text(json.dumps(
        {"plan_id": plan_id, "plan": plan_record, "base": base,
         "stats": {k: v for k, v in stats.items() if k != "segment_lengths"}}, indent=1, default=str))
    _install(dest, root)
    shutil.rmtree(work, ignore_errors=True)
    url = None
    if cfg.output.push_to_hub:
        url = push_to_hub(root, cfg.output.repo_id, cfg.output.private)
    print(summary_table(stats, cfg.k))
    print(f"pairs dataset: {root}" + (f"  (pushed to {url})" if url else ""))
    print(f"train: lerobot-train --policy.type=prefflow --policy.base_path={cfg.policy.path} "
          f"--dataset.repo_id={cfg.output.repo_id} --dataset.root={root} --policy.scored_steps={cfg.k} ...")
    return {"output": str(root), "stats": stats, "url": url, **timing}


def parse_args(argv: Sequence[str] | None = None) -> PairsConfig:
    import draccus

    return draccus.parse(config_class=PairsConfig, args=list(sys.argv[1:] if argv is None else argv))


def main(argv: Sequence[str] | None = None) -> int:
    from ..base import BaseResolutionError
    from .robot_chunks import IncompatibleBaseError

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_args(argv)
    try:
        run(cfg)
    except (PairsError, IncompatibleBaseError, BaseResolutionError) as err:
        print(f"prefflow-pairs: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
