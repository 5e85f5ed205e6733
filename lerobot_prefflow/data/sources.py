"""The datasets `prefflow-pairs` reads: takeover recordings and expert demos, opened as lerobot-train opens them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .pairs_config import PairsError
from .windows import intervention_mask

# lerobot-rollout's DAgger strategy (rollout/context.py) and HIL-SERL's replay buffer (rl/buffer.py).
KNOWN_INTERVENTION_KEYS = ("intervention", "complementary_info.is_intervention")
# A takeover flag is one bool, or one 0/1 number (HIL-SERL's float32), per frame.
FLAG_DTYPES = ("bool", "int8", "int16", "int32", "int64", "uint8", "float16", "float32", "float64")
RECOPY = ("copy it again from the recording (an interrupted copy, download or recording cuts files short), or for a "
          "Hub dataset delete the local copy so that it is downloaded again")


def _episode_list(episodes) -> str:
    episodes = sorted(int(e) for e in episodes)
    return "[" + ",".join(map(str, episodes)) + "]"


def _read_local_episodes(root: Path) -> list[dict]:
    """meta/episodes of a local v3 dataset, read with pyarrow alone (the index columns, not the stats)."""
    import pyarrow.parquet as pq

    rows = []
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        names = pq.read_schema(path).names
        cols = [c for c in names if not c.startswith("stats/") and c != "tasks"]
        rows += pq.read_table(path, columns=cols).to_pylist()
    return sorted(rows, key=lambda r: r["episode_index"])


def diagnose_local_dataset(root: Path, flag: str) -> list[str]:
    """Why LeRobot cannot open the dataset at `root`: damaged or missing data files, empty episodes, missing
    videos. One sentence (with its fix) per problem; [] when none of these is found."""
    import pyarrow.parquet as pq

    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        return []
    try:
        info = json.loads(info_path.read_text())
        episodes = _read_local_episodes(root)
    except Exception as err:  # noqa: BLE001
        return [f"its metadata (meta/info.json, meta/episodes/) cannot be read ({type(err).__name__}: {err}); {RECOPY}"]
    problems = []
    by_data_file: dict[str, list[int]] = {}
    for ep in episodes:
        rel = info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        by_data_file.setdefault(rel, []).append(ep["episode_index"])
    for path in sorted((root / "data").glob("*/*.parquet")):
        by_data_file.setdefault(str(path.relative_to(root)), [])
    for rel, eps in sorted(by_data_file.items()):
        path = root / rel
        held = f"; it holds episode(s) {_episode_list(eps)}" if eps else ""
        if not path.is_file():
            problems.append(f"the data file {rel} is missing{held}. Copy it from the recording")
            continue
        try:
            pq.read_metadata(path)
        except Exception as err:  # noqa: BLE001
            problems.append(f"the data file {rel} is damaged ({type(err).__name__}: {err}){held}. The file is cut "
                            f"short or overwritten: {RECOPY}")
    empty = [ep["episode_index"] for ep in episodes if int(ep["length"]) == 0]
    if empty:
        others = [ep["episode_index"] for ep in episodes if int(ep["length"]) > 0]
        problems.append(f"episode(s) {_episode_list(empty)} have 0 frames (meta/episodes says length 0: a recording "
                        "that stopped before its first frame was saved), and LeRobot cannot open a dataset with an "
                        f"empty episode. Convert the others: `{flag}.episodes={_episode_list(others)}`")
    video_keys = [k for k, f in info.get("features", {}).items() if f.get("dtype") == "video"]
    for key in video_keys:
        missing: dict[str, list[int]] = {}
        for ep in episodes:
            if f"videos/{key}/chunk_index" not in ep:
                continue
            rel = info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                            file_index=ep[f"videos/{key}/file_index"])
            if int(ep["length"]) > 0 and not (root / rel).is_file():
                missing.setdefault(rel, []).append(ep["episode_index"])
        for rel, eps in missing.items():
            others = [ep["episode_index"] for ep in episodes if ep["episode_index"] not in eps and int(ep["length"])]
            problems.append(f"the video file {rel} (camera `{key}`, episode(s) {_episode_list(eps)}) is missing. "
                            "Copy it from the recording" + (f", or convert the other episodes: `{flag}.episodes="
                                                            f"{_episode_list(others)}`" if others else ""))
    return problems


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
        self.flag = f"--{what}s"  # the CLI group: --takeovers.* / --demos.*
        try:
            self.ds = LeRobotDataset(args.repo_id, root=args.root, revision=args.revision, episodes=args.episodes,
                                     return_uint8=True)
        except Exception as err:  # noqa: BLE001
            where = f"root={args.root}" if args.root else "the Hub / $HF_LEROBOT_HOME"
            problems = diagnose_local_dataset(Path(args.root), self.flag) if args.root else []
            if problems:
                raise PairsError(f"The {what} dataset `{args.repo_id}` ({where}) cannot be opened: "
                                 + "; and ".join(problems) + ".") from err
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
            return self._check_flag_feature(requested)
        for key in KNOWN_INTERVENTION_KEYS:
            if key in self.features:
                return self._check_flag_feature(key)
        raise PairsError(
            f"The {self.what} dataset `{self.repo_id}` has no per-frame takeover flag: none of "
            f"{', '.join(KNOWN_INTERVENTION_KEYS)} (lerobot-rollout DAgger / HIL-SERL). Its columns are: "
            f"{', '.join(keys)}. Name the column that is true on human frames with "
            "`--takeovers.intervention_key=<column>`."
        )

    def _check_flag_feature(self, key: str) -> str:
        ft = self.features[key]
        shape = tuple(ft.get("shape") or ())
        if ft.get("dtype") not in FLAG_DTYPES or int(np.prod(shape)) != 1:
            raise PairsError(
                f"The {self.what} dataset `{self.repo_id}` stores `{key}` as {ft.get('dtype')} of shape {shape} per "
                "frame, which is no takeover flag: a flag is one bool per frame (lerobot-rollout DAgger's "
                "`intervention`, bool (1,)) or one 0/1 number (HIL-SERL's `complementary_info.is_intervention`, "
                "float32 (1,)). Name the column that is true on human frames with "
                "`--takeovers.intervention_key=<column>`, or rewrite this one as bool (1,)."
            )
        return key

    def _bad_values(self, ep: int, frames: np.ndarray, columns: dict) -> str | None:
        """The first non-finite `action` / `observation.state` value or non-0/1 flag of one episode, in words."""
        for key, values in columns.items():
            if values is None:
                continue
            v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
            bad = ~np.isin(v, (0.0, 1.0)) if key == self.flag_key else ~np.isfinite(v)
            if bad.any():
                row, dim = (int(i) for i in np.argwhere(bad)[0])
                what = "not 0/1" if key == self.flag_key else "not finite"
                return (f"episode {ep} frame {int(frames[row])}: `{key}`[{dim}] = {v[row, dim]:g} ({what}; "
                        f"{int(bad.any(axis=1).sum())} such frame(s) in this episode)")
        return None

    def _read_episodes(self) -> list[EpisodeRows]:
        import torch

        cols = ["episode_index", "frame_index", "action"] + ([self.flag_key] if self.flag_key else [])
        has_state = "observation.state" in self.features  # read for the finiteness check, kept when asked for
        cols += ["observation.state"] if has_state else []
        try:
            table = self.ds.hf_dataset.select_columns(cols)[:]
        except Exception as err:  # noqa: BLE001
            problems = diagnose_local_dataset(self.root, self.flag) or [f"{type(err).__name__}: {err}"]
            raise PairsError(f"Cannot read {', '.join(cols)} of the {self.what} dataset `{self.repo_id}` "
                             f"({self.root}): " + "; and ".join(problems) + ".") from err

        def arr(col):
            values = table[col]
            if values and isinstance(values[0], torch.Tensor):
                return torch.stack(values).numpy()
            return np.asarray(values)

        ep = arr("episode_index").reshape(-1).astype(np.int64)
        fr = arr("frame_index").reshape(-1).astype(np.int64)
        actions = arr("action").astype(np.float32)
        raw_flags = arr(self.flag_key) if self.flag_key else None
        if raw_flags is not None and raw_flags.ndim > 1 and int(np.prod(raw_flags.shape[1:])) != 1:
            raise PairsError(f"The takeover flag `{self.flag_key}` of `{self.repo_id}` holds {raw_flags.shape[1:]} "
                             "values per frame (its metadata says one): the data file does not match meta/info.json. "
                             "Name a one-value column with `--takeovers.intervention_key=<column>`, or repair it.")
        states = arr("observation.state").astype(np.float32) if has_state else None
        meta_eps = self.meta.episodes
        lengths = {} if meta_eps is None else dict(zip(meta_eps["episode_index"], meta_eps["length"], strict=True))
        out, bad = [], []
        for e in np.unique(ep):
            rows = np.flatnonzero(ep == e)
            rows = rows[np.argsort(fr[rows], kind="stable")]
            frames = fr[rows]
            if not np.array_equal(frames, np.arange(len(frames))) or lengths.get(int(e), len(rows)) != len(rows):
                raise PairsError(f"Episode {int(e)} of `{self.repo_id}` has non-contiguous frame indices or another "
                                 f"number of frames ({len(rows)}) than meta/episodes says ({lengths.get(int(e))}); the "
                                 "dataset is damaged (re-record or repair it with lerobot-edit-dataset).")
            problem = self._bad_values(int(e), frames, {
                "action": actions[rows], "observation.state": states[rows] if states is not None else None,
                **({self.flag_key: raw_flags[rows]} if raw_flags is not None else {})})
            if problem:
                bad.append((int(e), problem))
                continue
            flags = intervention_mask(raw_flags[rows]) if raw_flags is not None else None
            out.append(EpisodeRows(int(e), rows, frames, actions[rows], flags,
                                   states[rows] if self.read_states else None))
        if bad:
            keep = [x.episode for x in out]
            raise PairsError(
                f"The {self.what} dataset `{self.repo_id}` ({self.root}) has values no pair may carry: "
                + "; ".join(p for _, p in bad[:5]) + (f"; and {len(bad) - 5} more episode(s)" if len(bad) > 5 else "")
                + ". (Actions and states must be finite: a NaN or inf would enter the human chunk, the base's input "
                "and the scorer's loss; a takeover flag is 0 or 1.) "
                + ("If that column is not the takeover flag, name the one that is true on human frames with "
                   "`--takeovers.intervention_key=<column>`. " if any("not 0/1" in p for _, p in bad) else "")
                + f"Repair or re-record episode(s) {_episode_list(e for e, _ in bad)}"
                + (f", or leave them out: `{self.flag}.episodes={_episode_list(keep)}`." if keep else ".")
            )
        return out

    def probe(self, starts: dict[int, list[int]]) -> None:
        """Read the first and last frame each episode contributes (`starts`: episode -> frames), so that a damaged
        camera file stops the run before the base is loaded, naming episode, frame and file."""
        by_episode = {x.episode: x for x in self.episodes}
        for episode, frames in starts.items():
            for s in sorted({frames[0], frames[-1]}):
                self.item(by_episode[episode].rows[s], episode, s)

    def _culprit_videos(self, episode: int, frame: int) -> str:
        """Which camera files of `episode` cannot be decoded at `frame` (best effort, for the error message)."""
        try:
            from lerobot.datasets.video_utils import decode_video_frames
            from lerobot.utils.import_utils import get_safe_default_video_backend

            ep = self.meta.episodes[episode]
            bad = []
            for key in self.meta.video_keys:
                rel = self.meta.get_video_file_path(episode, key)
                holders = [i for i in range(len(self.meta.episodes)) if self.meta.get_video_file_path(i, key) == rel]
                try:
                    decode_video_frames(self.root / rel, [ep[f"videos/{key}/from_timestamp"] + frame / self.fps],
                                        self.ds.tolerance_s, get_safe_default_video_backend(), return_uint8=True)
                except Exception:  # noqa: BLE001
                    bad.append(f"camera `{key}` ({rel}, which holds episode(s) {_episode_list(holders)})")
            return ", " + ", ".join(bad) if bad else ""
        except Exception:  # noqa: BLE001
            return ""

    def item(self, row: int, episode: int, frame: int) -> dict:
        try:
            return self.ds[int(row)]
        except Exception as err:  # noqa: BLE001
            culprit = self._culprit_videos(episode, frame) if self.meta.video_keys else ""
            raise PairsError(f"Cannot read frame {frame} of episode {episode} of the {self.what} dataset "
                             f"`{self.repo_id}` ({self.root}){culprit}: {type(err).__name__}: {err}. If a file is "
                             f"damaged or cut short, {RECOPY}; or leave the episodes it holds out with "
                             f"`{self.flag}.episodes=[...]`.") from err

    def describe(self) -> dict:
        return {"repo_id": self.repo_id, "root": str(self.root), "revision": self.args.revision,
                "episodes": self.args.episodes, "total_episodes": int(self.meta.total_episodes),
                "total_frames": int(self.meta.total_frames), "fps": self.fps,
                "codebase_version": self.meta.info.get("codebase_version")}
