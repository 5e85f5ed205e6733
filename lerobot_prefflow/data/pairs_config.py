"""The configuration of `prefflow-pairs` (draccus: `--takeovers.repo_id=... --policy.path=... --output.root=...`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


class PairsError(RuntimeError):
    """A user-facing problem with the inputs or the output location."""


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
    # Joins (two corrections recorded as one unbroken run of flagged frames, data/segments.py): a JSON-lines file
    # of segment boundaries, `{"episode": e, "cuts": [frame, ...]}` per line, or the simulated human's
    # `<--teleop.link_dir>/human.jsonl`.
    segments_file: str | None = None
    # Also cut a run where `observation.state` moves by more than this between consecutive frames (max over
    # `state_step_dims`, default all dims): a step no control step can make, e.g. an unrecorded follower slide.
    max_state_step: float | None = None
    state_step_dims: list[int] | None = None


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
    # The frozen base (pi05, pi0 or SmolVLA; backbones/registry.py): a `pretrained_model` folder or a Hub id. The same base the scorer guides.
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
    # K: window length = the number of scored action steps (train with the same `--policy.scored_steps`).
    scored_steps: int = 10
    # d: pair the human actions s+d … s+d+K−1 with base steps [d, d+K) sampled at the observation of frame s (the
    # window of a chunk the RTC queue executes when inference takes d control steps; 0 = the first K steps). Train
    # with the same `--policy.scored_offset`; it is recorded in meta/prefflow_pairs.json and checked there.
    scored_offset: int = 0
    # Window stride inside a takeover segment.
    stride: int = 1
    # Base seed of the robot chunks' noise; each pair's seed derives from (seed, episode, frame).
    seed: int = 0
    # Put the windows of a seeded random share of the takeover episodes (and the anchors of the same share of the
    # demo episodes) into a second dataset, `<output.root>_holdout` (repo id `<output.repo_id>_holdout`), for
    # `prefflow-tune`. 0: no held-out dataset. Split by episode (data/split.py); both sides' episodes are recorded
    # in each dataset's meta/prefflow_pairs.json.
    holdout_fraction: float = 0.0
    holdout_seed: int = 0
    # Continue an interrupted conversion (finished episodes are kept in the work folder).
    resume: bool = False
    # Replace an existing output (and discard an interrupted conversion's work folder).
    overwrite: bool = False
    # Show tqdm progress bars (with ETA) while sampling robot chunks and writing the dataset.
    progress: bool = True


def validate_args(cfg: PairsConfig) -> None:
    if not cfg.takeovers.repo_id:
        raise PairsError("Name the takeover recordings: `--takeovers.repo_id=<user/rollout_x>` "
                         "[`--takeovers.root=<folder>`].")
    if not cfg.policy.path:
        raise PairsError("Name the frozen base the pairs are for: `--policy.path=<pi05 pretrained_model folder or "
                         "Hub id>` (the same base you pass to lerobot-train as `--policy.base_path`).")
    if not cfg.output.repo_id:
        raise PairsError("Name the output dataset: `--output.repo_id=<user/pairs_x>` [`--output.root=<folder>`].")
    if cfg.scored_steps <= 0 or cfg.stride <= 0 or cfg.demos.stride <= 0 or cfg.policy.batch_size <= 0:
        raise PairsError("`--scored_steps`, `--stride`, `--demos.stride` and `--policy.batch_size` must be > 0.")
    if cfg.scored_offset < 0:
        raise PairsError(f"`--scored_offset` must be ≥ 0 (a number of control steps), got {cfg.scored_offset}.")
    if cfg.takeovers.max_state_step is not None and cfg.takeovers.max_state_step <= 0:
        raise PairsError(f"`--takeovers.max_state_step` must be > 0 (state units per frame), got "
                         f"{cfg.takeovers.max_state_step}.")
    if cfg.takeovers.segments_file and not Path(cfg.takeovers.segments_file).is_file():
        raise PairsError(f"`--takeovers.segments_file={cfg.takeovers.segments_file}` does not exist.")
    if not 0.0 <= cfg.holdout_fraction < 1.0:
        raise PairsError(f"`--holdout_fraction` is the share of takeover episodes held out, in [0, 1); got "
                         f"{cfg.holdout_fraction}.")
    if cfg.resume and cfg.overwrite:
        raise PairsError("Pass either `--resume` (continue) or `--overwrite` (start over), not both.")


def output_paths(cfg: PairsConfig) -> tuple[Path, Path]:
    """The output dataset's folder and the work folder beside it (`.<name>.prefflow-work`)."""
    if cfg.output.root:
        root = Path(cfg.output.root).expanduser().resolve()
    else:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        root = (HF_LEROBOT_HOME / cfg.output.repo_id).resolve()
    return root, root.parent / f".{root.name}.prefflow-work"
