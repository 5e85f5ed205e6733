"""The Hub behaviour of `PrefflowPolicy`: our model card, scorer-only uploads and safe loading.

LeRobot 0.7's end of training (`lerobot.common.train_utils.publish_trained_model`) calls `policy.push_to_hub(repo_id,
...)` (ours: the scorer only, with our card), pushes the processors, then commits LeRobot's own generic card and
`train_config.json` last (see `lerobot_prefflow.hub`); `from_pretrained` (lerobot-eval's `make_policy`) downloads only
`*.json` + `*.safetensors` of the scorer before LeRobot reads it.
"""

from __future__ import annotations

import copy
import errno
import json
import logging
import os
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

from ...atomic import DiskFullError, disk_full_message, is_disk_full
from ...base import BASE_WEIGHTS, BaseResolutionError
from ...hub.card import dataset_context, render_model_card, training_context
from ...hub.download import adopt_trained_fields, base_needed_message, check_scorer_folder, download_scorer
from ...hub.upload import finalize_staged, require_repo_id, require_token, upload_scorer_folder

logger = logging.getLogger(__name__)


class PrefflowHubMixin:
    """Hub behaviour of `PrefflowPolicy` (model card, scorer-only uploads, safe loading). Mixed in before
    PreTrainedPolicy, so these override LeRobot's methods of the same names."""

    # -- card -----------------------------------------------------------------------------------------------------
    def generate_model_card(self, dataset_repo_id: str | None = None, model_type: str | None = None,
                            license: str | None = None, tags: list[str] | None = None, cfg=None, dataset_meta=None,
                            *, metrics: dict | None = None, results: Any = None, scorer_file: Path | None = None,
                            repo_id: str | None = None):
        """Our card (LeRobot's generic card has no base, no K/λ, no metrics)."""
        base = getattr(self, "_frozen_base", None)
        return render_model_card(
            self.config, repo_id=repo_id or self.config.repo_id, dataset_repo_id=dataset_repo_id,
            dataset=dataset_context(dataset_meta), training=training_context(cfg), metrics=metrics,
            results=results if results is not None else os.environ.get("PREFFLOW_CARD_RESULTS") or None,
            scorer_file=scorer_file, base_type=getattr(getattr(base, "config", None), "type", None),
        )

    # -- saving (lerobot-train's checkpoints, save_pretrained) -------------------------------------------------------
    def _save_pretrained(self, save_directory: Path) -> None:
        """LeRobot's save, except on a full disk: the files it had begun (config.json, a cut-short
        model.safetensors) are removed, so the folder does not look like a checkpoint, and the error names the
        folder, the free space and the space the scorer needs. lerobot-train then stops before it points
        `checkpoints/last` at this step: `last` stays on the previous complete checkpoint."""
        save_directory = Path(save_directory)
        try:
            super()._save_pretrained(save_directory)
        except Exception as err:
            if not is_disk_full(err):
                raise
            for name in ("config.json", BASE_WEIGHTS):
                (save_directory / name).unlink(missing_ok=True)
            needed = sum(t.numel() * t.element_size() for t in self.state_dict().values())
            raise DiskFullError(errno.ENOSPC, disk_full_message(
                save_directory, needed, f"the scorer's {BASE_WEIGHTS}", f"{type(err).__name__}: {err}")) from err

    def _stage_and_upload(self, repo_id: str, *, token=None, private=None, branch=None, create_pr=None,
                          commit_message=None, metrics=None, dataset_repo_id=None):
        with TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
            staged = Path(tmp) / "scorer"
            self.save_pretrained(staged)
            pinned = finalize_staged(staged)
            config = self.config
            card_config = copy.copy(config)  # the card shows the pinned base revision that was uploaded
            card_config.base_revision = pinned.get("base_revision")
            original, self.config = self.config, card_config
            try:
                card = self.generate_model_card(dataset_repo_id, self.name, config.license, config.tags,
                                                metrics=metrics,
                                                scorer_file=staged / BASE_WEIGHTS, repo_id=repo_id)
            finally:
                self.config = original
            card.save(str(staged / "README.md"))
            commit = upload_scorer_folder(staged, repo_id, token=token, private=private, branch=branch,
                                          create_pr=create_pr, commit_message=commit_message)
        logger.info("prefflow: scorer pushed to %s", getattr(getattr(commit, "repo_url", None), "url", repo_id))
        return commit

    # -- policy.push_to_hub(...) / save_pretrained(push_to_hub=True) ----------------------------------------------
    def push_to_hub(self, repo_id: str, *, commit_message: str | None = None, private: bool | None = None,
                    token: str | None = None, branch: str | None = None, create_pr: bool | None = None,
                    allow_patterns=None, ignore_patterns=None, delete_patterns=None, card_kwargs: dict | None = None):
        """Scorer-only upload with our card (no processors: push them with `preprocessor.push_to_hub(repo_id)`
        or publish a whole checkpoint with `prefflow-push`). lerobot-train 0.7 calls this first when it publishes;
        its last commit then replaces README.md with LeRobot's generic card (no hook chooses the card there), so
        `prefflow-push` is what publishes our card with held-out metrics."""
        card_kwargs = card_kwargs or {}
        return self._stage_and_upload(
            require_repo_id(repo_id), token=require_token(token), private=private, branch=branch,
            create_pr=create_pr, commit_message=commit_message, metrics=card_kwargs.get("metrics"),
            dataset_repo_id=card_kwargs.get("dataset_repo_id"),
        )

    # -- loading -----------------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, revision: str | None = None, **kwargs):
        """Fetch only `*.json` + `*.safetensors` of the scorer (at `revision`), then LeRobot's loader on that
        folder; the base is resolved from the config (`base_path`/`base_revision`, overridable)."""
        source = str(pretrained_name_or_path)
        label = kwargs.pop("hub_source", None) or source  # what the user asked for (load_scorer passes the repo id)
        hub_kwargs = {k: kwargs.pop(k) for k in ("cache_dir", "token", "force_download", "local_files_only",
                                                  "proxies", "resume_download") if k in kwargs}
        from_hub = not Path(source).is_dir()
        folder = download_scorer(source, revision, **hub_kwargs) if from_hub else Path(source)
        if not kwargs.pop("scorer_checked", False):  # load_scorer checked it already (processors included)
            # before the base is loaded; a Hub scorer needs its processors (lerobot-eval loads them next)
            check_scorer_folder(folder, label, revision, processors=from_hub, from_hub=from_hub)
        recorded = json.loads((folder / "config.json").read_text())
        if config is not None:
            adopt_trained_fields(config, recorded, source)
        try:
            return super().from_pretrained(folder, config=config, **kwargs)
        except BaseResolutionError as err:
            used = getattr(config, "base_path", None) if config is not None else recorded.get("base_path")
            raise BaseResolutionError(f"{err}\n{base_needed_message(label, revision, recorded, used)}") from err
