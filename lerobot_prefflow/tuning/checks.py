"""What `prefflow-tune` checks before it trusts a held-out set: the same base, no episode the scorer trained on."""

from __future__ import annotations

import json
from pathlib import Path

from ..data.split import read_pairs_meta, source_episodes
from .metrics import TuningError


def check_same_base(scorer_config: dict, holdout_meta: dict, scorer_path: str, holdout_root: str | Path) -> None:
    """The held-out robot chunks must come from the base the scorer guides (its recorded weight fingerprint)."""
    want, have = scorer_config.get("base_fingerprint"), (holdout_meta.get("base") or {}).get("fingerprint")
    if want and have and want != have:
        base = holdout_meta.get("base") or {}
        raise TuningError(
            f"The scorer {scorer_path} guides the base with weights {want} (`base_fingerprint` in its config.json, "
            f"base `{scorer_config.get('base_path')}`), but the held-out pairs {holdout_root} were sampled from base "
            f"`{base.get('path')}` with weights {have}. Convert the held-out takeovers with that scorer's base: "
            f"`prefflow-pairs --policy.path={scorer_config.get('base_path')} --holdout_fraction=...`, or tune the "
            "scorer trained on this base.")
    if not want or not have:
        raise TuningError(f"Cannot tell which base {'the scorer ' + scorer_path if not want else holdout_root} "
                          "belongs to (no base fingerprint recorded). Tune a scorer saved by lerobot-train on pairs "
                          "made by prefflow-pairs.")


def training_pairs_meta(scorer_dir: Path) -> tuple[dict | None, dict | None, str]:
    """The scorer's training pairs meta (from train_config.json's dataset), its dataset config, and where it was
    looked for (or why not)."""
    path = scorer_dir / "train_config.json"
    if not path.is_file():
        return None, None, f"{path} does not exist"
    dataset = (json.loads(path.read_text()).get("dataset") or {})
    root = dataset.get("root")
    if not root and dataset.get("repo_id"):
        from lerobot.utils.constants import HF_LEROBOT_HOME

        root = str(HF_LEROBOT_HOME / dataset["repo_id"])
    if not root or not Path(root).is_dir():
        return None, dataset, f"the training dataset `{dataset.get('repo_id')}` ({root}) is not on this machine"
    meta = read_pairs_meta(root)
    if meta is None:
        return None, dataset, f"{root} has no meta/prefflow_pairs.json (not made by prefflow-pairs)"
    return meta, dataset, str(root)


def check_no_overlap(holdout_meta: dict, holdout_root: str | Path, scorer_dir: Path) -> dict:
    """Refuse held-out episodes the scorer was trained on. Returns what was checked (for tuning.json)."""
    train_meta, dataset, where = training_pairs_meta(scorer_dir)
    if train_meta is None:
        return {"checked": False, "reason": where}
    held = source_episodes(holdout_meta)
    trained = source_episodes(train_meta, dataset.get("episodes") if dataset else None)
    found = {}
    for kind, source in (("takeover_episodes", "takeovers"), ("demo_episodes", "demos")):
        a, b = (holdout_meta.get("plan") or {}).get(source) or {}, (train_meta.get("plan") or {}).get(source) or {}
        if not a or not b or a.get("repo_id") != b.get("repo_id"):
            continue  # another recording: no shared episodes
        shared = sorted(set(held[kind]) & set(trained[kind]))
        if shared:
            found[kind] = (a.get("repo_id"), shared)
    if found:
        listed = "; ".join(f"{kind.replace('_', ' ')} {eps} of `{repo}`" for kind, (repo, eps) in found.items())
        raise TuningError(
            f"The held-out pairs {holdout_root} overlap the scorer's training data ({where}, named by "
            f"{scorer_dir / 'train_config.json'}): {listed}. Tuning on them would reward memorisation. Convert with "
            "`prefflow-pairs --holdout_fraction=0.2`, train on `<output.root>` and tune on `<output.root>_holdout`, or "
            "hold out takeover episodes the scorer never saw.")
    return {"checked": True, "training_pairs": where, "training_takeover_episodes": trained["takeover_episodes"],
            "training_demo_episodes": trained["demo_episodes"]}
