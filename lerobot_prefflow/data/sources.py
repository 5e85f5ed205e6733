"""The datasets `prefflow-pairs` reads: takeover recordings and expert demos, opened as lerobot-train opens them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .pairs_config import PairsError
from .windows import intervention_mask

# lerobot-rollout's DAgger strategy (rollout/context.py) and HIL-SERL's replay buffer (rl/buffer.py).
KNOWN_INTERVENTION_KEYS = ("intervention", "complementary_info.is_intervention")


@dataclass
class EpisodeRows:
    episode: int
    rows: np.ndarray  # positions in the (possibly episode-filtered) hf_dataset, in frame order
    frames: np.ndarray  # frame_index of each row
    actions: np.ndarray  # (T, A) float32
    flags: np.ndarray | None = None  # (T,) bool, takeovers only
    states: np.ndarray | None = None  # (T, S) float32 `observation.state`, when asked for (join detection)


class Source:
    """One input dataset, opened read-only as lerobot-train opens it (`return_uint8=True`)."""

    def __init__(self, args, what: str, intervention_key: str | None = None, needs_flag: bool = False,
                 read_states: bool = False):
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
        if read_states and "observation.state" not in self.features:
            raise PairsError(f"The {what} dataset `{self.repo_id}` has no `observation.state`, so state jumps "
                             "cannot mark joins; drop `--takeovers.max_state_step`.")
        self.read_states = read_states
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
        cols += ["observation.state"] if self.read_states else []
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
        states = arr("observation.state").astype(np.float32) if self.read_states else None
        out = []
        for e in np.unique(ep):
            rows = np.flatnonzero(ep == e)
            rows = rows[np.argsort(fr[rows], kind="stable")]
            frames = fr[rows]
            if not np.array_equal(frames, np.arange(len(frames))):
                raise PairsError(f"Episode {int(e)} of `{self.repo_id}` has non-contiguous frame indices; the "
                                 "dataset is damaged (re-record or repair it with lerobot-edit-dataset).")
            out.append(EpisodeRows(int(e), rows, frames, actions[rows], flags[rows] if flags is not None else None,
                                   states[rows] if states is not None else None))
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
