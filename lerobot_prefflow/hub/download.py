"""Fetching a scorer from the Hub: only `*.json` and `*.safetensors` (never a pickle), cache-first, offline-aware."""

from __future__ import annotations

import logging
from pathlib import Path

from ..base import describe_base, hub_offline, local_copy_hint

logger = logging.getLogger(__name__)

SCORER_READ_PATTERNS = ["*.json", "*.safetensors"]
# Fields fixed by the trained weights: at load time they always come from the repo's own config.json.
TRAINED_FIELDS = ("base_fingerprint", "scored_steps", "scorer_width", "scorer_heads", "scorer_layers",
                  "feature_source", "temporal_self_attention")


def download_scorer(repo_id: str, revision: str | None = None, **hub_kwargs) -> Path:
    """A local snapshot of a scorer repo with only `*.json` and `*.safetensors` (cache-first, offline-aware)."""
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import (
        HFValidationError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    hub_kwargs = {k: v for k, v in hub_kwargs.items() if v is not None and k in
                  ("cache_dir", "token", "force_download", "local_files_only", "proxies")}
    if hub_offline():  # see base.resolve_base: needed for pinned commits
        hub_kwargs["local_files_only"] = True
    try:
        return Path(snapshot_download(repo_id, revision=revision, allow_patterns=SCORER_READ_PATTERNS, **hub_kwargs))
    except RevisionNotFoundError as err:
        raise FileNotFoundError(f"Scorer `{repo_id}` has no revision `{revision}`.") from err
    except RepositoryNotFoundError as err:
        raise FileNotFoundError(f"No scorer repo `{repo_id}` on the Hub (or it is private: `hf auth login`).") from err
    except (LocalEntryNotFoundError, HFValidationError) as err:
        raise FileNotFoundError(
            f"Scorer `{repo_id}` (revision {revision or 'main'}) is not in the local Hub cache and cannot be "
            f"downloaded ({type(err).__name__}: {err}). Download it once while online: `hf download {repo_id}"
            f"{' --revision ' + revision if revision else ''} --include '*.json' '*.safetensors'`, or pass the path "
            "of a local scorer folder."
        ) from err


def adopt_trained_fields(config, recorded: dict, source: str) -> None:
    """The weights define these fields; a config built elsewhere (e.g. lerobot-eval 0.6.1 reads config.json from
    the default branch even when a revision is asked for) must not override them."""
    for name in TRAINED_FIELDS:
        if name in recorded and getattr(config, name, None) != recorded[name]:
            logger.warning("prefflow: %s=%r from %s's config.json replaces %r.", name, recorded[name], source,
                           getattr(config, name, None))
            setattr(config, name, recorded[name])


def base_needed_message(source: str, revision: str | None, recorded: dict, used: str | None) -> str:
    needed = describe_base(recorded.get("base_path"), recorded.get("base_revision"), recorded.get("base_fingerprint"))
    tried = f" It looked for the base at `{used}`." if used and used != recorded.get("base_path") else ""
    return (f"The scorer `{source}`{f' (revision {revision})' if revision else ''} needs the base {needed}.{tried} "
            f"{local_copy_hint(recorded.get('base_path'), recorded.get('base_revision'))}")
