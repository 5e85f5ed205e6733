"""The pairs dataset that `lerobot-train --policy.type=prefflow` consumes: one frame per training sample.

A frame is either a *pair* (a takeover window: state s_i, the human chunk a^H and a robot chunk a^R sampled from
the frozen base at s_i) or an *anchor* (a frame of an expert demonstration and its next K expert actions, used by
the zero-gradient loss). lerobot-train's preprocessor forwards only `observation.*`, `action`, `*_is_pad` and a
few index keys to the policy, so everything the loss needs lives under `observation.prefflow.*`.

| key                               | dtype   | shape  | meaning                                                       |
|-----------------------------------|---------|--------|---------------------------------------------------------------|
| observation.images.<cam>          | video   | H,W,3  | the base's cameras at the window start (as recorded)          |
| observation.state                 | float32 | S      | robot state at the window start (as recorded)                 |
| action                            | float32 | A      | the recorded action at the window start (a^H[0] / a^E[0])     |
| observation.prefflow.human_chunk  | float32 | K,A    | pairs: the K human actions; anchors: the K expert actions     |
| observation.prefflow.robot_chunk  | float32 | K,A    | pairs: first K steps of one base sample at s_i; anchors: 0    |
| observation.prefflow.role         | float32 | 1      | 1 = pair, 2 = anchor, 3 = outcome sample (QGF critic)         |
| observation.prefflow.outcome      | float32 | 1      | outcome samples only: 1 = from a success, 0 = from a failure  |
| prefflow.seed                     | int64   | 1      | the noise seed of the robot chunk (pairs), to reproduce it    |
| prefflow.source_episode           | int64   | 1      | episode index in the source dataset                           |
| prefflow.source_frame             | int64   | 1      | frame index of the window start in the source episode         |

Chunks are stored in the robot's action units (like `action`); the policy maps them into the base's normalised
action coordinates with the base's own action statistics, so losses and gradients live where guidance acts.
Output episodes mirror source episodes (takeover rollouts and demos kept apart), so splits can group by rollout.
"""

from __future__ import annotations

import json
from pathlib import Path

# Columns that only the training loss reads; a deployed policy never receives them (see
# PrefflowConfig.validate_features).
TRAINING_ONLY_PREFIX = "observation.prefflow."
HUMAN_CHUNK = "observation.prefflow.human_chunk"
ROBOT_CHUNK = "observation.prefflow.robot_chunk"
ROLE = "observation.prefflow.role"
OUTCOME = "observation.prefflow.outcome"
SEED = "prefflow.seed"
SOURCE_EPISODE = "prefflow.source_episode"
SOURCE_FRAME = "prefflow.source_frame"

ROLE_PAIR = 1.0
ROLE_ANCHOR = 2.0
ROLE_OUTCOME = 3.0  # the QGF baseline's critic: a trajectory-outcome label instead of a preference

CHUNK_KEYS = (HUMAN_CHUNK, ROBOT_CHUNK)
REQUIRED_KEYS = (HUMAN_CHUNK, ROBOT_CHUNK, ROLE)


def pair_features(scored_steps: int, action_dim: int) -> dict[str, dict]:
    """LeRobotDataset feature specs of the prefflow columns (the observation features come from the source)."""
    chunk = {"dtype": "float32", "shape": (scored_steps, action_dim), "names": None}
    scalar_int = {"dtype": "int64", "shape": (1,), "names": None}
    return {
        HUMAN_CHUNK: dict(chunk),
        ROBOT_CHUNK: dict(chunk),
        ROLE: {"dtype": "float32", "shape": (1,), "names": None},
        SEED: dict(scalar_int),
        SOURCE_EPISODE: dict(scalar_int),
        SOURCE_FRAME: dict(scalar_int),
    }


def check_pairs_features(features: dict, scored_steps: int, action_dim: int) -> None:
    """Raise a ValueError naming what is missing or mis-shaped, and how to make a valid pairs dataset."""
    missing = [k for k in REQUIRED_KEYS if k not in features]
    if missing:
        raise ValueError(
            f"The dataset has no {', '.join(missing)}: it is not a prefflow pairs dataset. Convert takeover "
            "recordings with `prefflow-pairs --takeovers.repo_id=... --demos.repo_id=... --policy.path=<base>` and "
            "train on its output."
        )
    for key in CHUNK_KEYS:
        shape = tuple(getattr(features[key], "shape", None) or features[key]["shape"])
        if shape[0] < scored_steps or shape[1] != action_dim:
            raise ValueError(
                f"`{key}` has shape {shape} but the scorer needs (≥{scored_steps}, {action_dim}) = (K, base action dim). "
                "Re-run prefflow-pairs with the same base and `--scored_steps` ≥ `--policy.scored_steps`, or lower "
                "`--policy.scored_steps`."
            )


PAIRS_META = "meta/prefflow_pairs.json"  # written by prefflow-pairs: its settings ("plan"), base and counts


def pairs_offset(root) -> int:
    """The `--scored_offset` a pairs dataset was converted with (0 when its metadata does not say: datasets made
    before the option existed, and synthetic ones, used the first K steps)."""
    path = Path(root) / PAIRS_META
    if not path.is_file():
        return 0
    return int(json.loads(path.read_text()).get("plan", {}).get("scored_offset", 0))


def check_pairs_offset(root, scored_offset: int) -> None:
    """Refuse to train a scorer for one chunk window on pairs converted for another."""
    converted = pairs_offset(root)
    if converted != scored_offset:
        raise ValueError(
            f"The pairs dataset at {root} was converted with `--scored_offset={converted}` (robot chunks are base "
            f"steps [{converted}, {converted}+K)), but the policy has `scored_offset={scored_offset}`. Train with "
            f"`--policy.scored_offset={converted}`, or convert again with `prefflow-pairs --scored_offset="
            f"{scored_offset}`."
        )
