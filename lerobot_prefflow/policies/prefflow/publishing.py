"""Publishing an existing checkpoint (`prefflow-push`): stage its uploadable files, check them, write our card."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors

from ...base import (
    BASE_WEIGHTS,
    BaseResolutionError,
    fingerprint_mismatch_message,
    fingerprint_weights,
    resolve_base,
)
from ...hub.card import dataset_context, render_model_card, training_context
from ...hub.card_metrics import DEFAULT_METRIC_FRAMES, compute_card_metrics
from ...hub.upload import PushError, check_scorer_only, finalize_staged, require_repo_id, require_token, \
    scorer_file_set, upload_scorer_folder
from .modeling_prefflow import PrefflowPolicy

PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")


def find_pretrained_model(path: str | Path) -> Path:
    """Accept a run's output dir, a `checkpoints/<step>` dir or a `pretrained_model` folder."""
    path = Path(path).expanduser()
    for candidate in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (candidate / "config.json").is_file() and (candidate / BASE_WEIGHTS).is_file():
            return candidate
    raise FileNotFoundError(f"No prefflow checkpoint in {path}: expected config.json + {BASE_WEIGHTS} in it, in "
                            "pretrained_model/ or in checkpoints/last/pretrained_model/ (a lerobot-train output).")


def stage_checkpoint(checkpoint: str | Path, staged: Path, *, repo_id: str, base_path: str | None = None,
                     base_revision: str | None = None, results: Any = None, compute_metrics: bool = True,
                     pairs_repo_id: str | None = None, pairs_root: str | None = None,
                     pairs_episodes: list[int] | None = None, max_frames: int = DEFAULT_METRIC_FRAMES) -> dict:
    """Copy the uploadable files of a checkpoint into `staged`, rewrite the base reference if asked (checked by
    fingerprint), compute the metrics and write our card. Returns the metrics (or None)."""
    source = find_pretrained_model(checkpoint)
    check_scorer_only(source)  # here too, so that an error names the checkpoint's file, not the staged copy
    missing = [name for name in PROCESSOR_FILES if not (source / name).is_file()]
    if missing:
        raise PushError(f"{source} lacks {', '.join(missing)}: lerobot-train writes the processors with every "
                        "checkpoint, and without them the scorer cannot be loaded (lerobot-eval, load_scorer). "
                        "Push a complete checkpoint (`checkpoints/last` points at the latest one).")
    staged.mkdir(parents=True, exist_ok=True)
    for name in scorer_file_set(source):
        if name == "README.md":
            continue
        (staged / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source / name, staged / name)
    check_scorer_only(staged)
    config_json = json.loads((staged / "config.json").read_text())
    if base_path is not None:
        resolved = resolve_base(base_path, base_revision)
        found = fingerprint_weights(resolved.path / BASE_WEIGHTS)
        if found != config_json.get("base_fingerprint"):
            raise BaseResolutionError(fingerprint_mismatch_message(config_json.get("base_fingerprint"), found,
                                                                   base_path, base_revision,
                                                                   config_json.get("base_path")))
        config_json["base_path"], config_json["base_revision"] = str(base_path), base_revision
        (staged / "config.json").write_text(json.dumps(config_json, indent=4))
    config_json = finalize_staged(staged)

    train_cfg = json.loads((staged / "train_config.json").read_text()) if (staged / "train_config.json").is_file() \
        else {}
    dataset_cfg = train_cfg.get("dataset") or {}
    dataset_repo_id = pairs_repo_id or dataset_cfg.get("repo_id")
    dataset_root = pairs_root if pairs_repo_id or pairs_root else dataset_cfg.get("root")
    if dataset_root and not Path(dataset_root).exists():
        dataset_root = None
    metrics = base_type = None
    config = PreTrainedConfig.from_pretrained(staged)
    if compute_metrics and dataset_repo_id:
        policy = PrefflowPolicy.from_pretrained(staged, config=config)
        base_type = policy.base.config.type
        pre, _ = make_pre_post_processors(config, pretrained_path=str(staged))
        eval_split = 0.0 if pairs_episodes is not None else float(dataset_cfg.get("eval_split") or 0.0)
        metrics = compute_card_metrics(policy, pre, dataset_repo_id, dataset_root,
                                       pairs_episodes if pairs_episodes is not None else dataset_cfg.get("episodes"),
                                       None if pairs_repo_id else dataset_cfg.get("revision"), eval_split,
                                       max_frames=max_frames)
    dataset = None
    if dataset_repo_id:
        try:
            from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

            dataset = dataset_context(LeRobotDatasetMetadata(dataset_repo_id, root=dataset_root))
        except Exception:  # noqa: BLE001  (the card just omits the sizes)
            dataset = None
    tuning = staged / "tuning.json"  # prefflow-tune's record (lerobot_prefflow/tuning/), uploaded with the scorer
    card = render_model_card(config, repo_id=repo_id, dataset_repo_id=dataset_repo_id, dataset=dataset,
                             training=training_context(train_cfg), metrics=metrics, results=results,
                             scorer_file=staged / BASE_WEIGHTS, base_type=base_type,
                             tuning=tuning if tuning.is_file() else None)
    card.save(str(staged / "README.md"))
    return metrics


def publish_checkpoint(checkpoint: str | Path, repo_id: str | None, *, token: str | None = None,
                       private: bool | None = None, branch: str | None = None, commit_message: str | None = None,
                       **stage_kwargs):
    """Publish an existing checkpoint's `pretrained_model` (scorer + processors + train config + our card)."""
    repo_id = require_repo_id(repo_id)
    token = require_token(token)
    with TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        staged = Path(tmp) / "scorer"
        stage_checkpoint(checkpoint, staged, repo_id=repo_id, **stage_kwargs)
        return upload_scorer_folder(staged, repo_id, token=token, private=private, branch=branch,
                                    commit_message=commit_message)
