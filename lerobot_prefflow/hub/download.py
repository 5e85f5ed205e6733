"""Fetching a scorer from the Hub: only `*.json` and `*.safetensors` (never a pickle), cache-first, offline-aware."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from ..base import describe_base, hub_offline, local_copy_hint

logger = logging.getLogger(__name__)

SCORER_READ_PATTERNS = ["*.json", "*.safetensors"]
# Files that unpickle when loaded (torch.load, pickle): a scorer never holds one, and none is ever read.
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt")
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
# Fields fixed by the trained weights: at load time they always come from the repo's own config.json.
# (The scorer's architecture beyond these is its config type, e.g. `prefflow_temporal`.)
TRAINED_FIELDS = ("base_fingerprint", "scored_steps", "scorer_width", "scorer_heads", "scorer_layers",
                  "feature_source")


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


class ScorerFolderError(FileNotFoundError):
    """A scorer folder (a local one or a Hub snapshot) lacks a file the scorer needs, or holds its weights only as a
    pickle; raised before any weights (the base's or the scorer's) are loaded."""


def _processor_files_missing(folder: Path) -> list[str]:
    missing = []
    for name in PROCESSOR_FILES:
        path = folder / name
        if not path.is_file():
            missing.append(name)
            continue
        try:
            steps = json.loads(path.read_text()).get("steps", [])
        except (OSError, ValueError, AttributeError):
            missing.append(f"{name} (unreadable)")
            continue
        missing += [step["state_file"] for step in steps if isinstance(step, dict) and step.get("state_file")
                    and not (folder / step["state_file"]).is_file()]
    return missing


def check_scorer_folder(folder: Path, label: str, revision: str | None = None, *, processors: bool,
                        from_hub: bool = False) -> None:
    """Refuse a scorer folder that cannot be a working scorer, before anything is loaded from it: no config.json,
    weights only as a pickle (or none), or (with `processors`) its processors missing. Pickle files next to a
    model.safetensors are ignored (never read) with a warning."""
    where = f"`{label}`" + (f" (revision {revision})" if revision else "") + ("" if str(folder) == label
                                                                              else f" ({folder})")
    pickles = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                     if p.suffix.lower() in PICKLE_SUFFIXES and p.is_file())
    elsewhere = ("Point at the `pretrained_model` folder of a lerobot-train checkpoint "
                 "(outputs/train/<run>/checkpoints/last/pretrained_model), which holds all of them"
                 if not from_hub else
                 f"Its publish was probably cut off (lerobot-train 0.7 pushes the scorer first and its processors in "
                 f"later commits): publish the whole checkpoint again, in one commit, with `prefflow-push "
                 f"<output_dir>/checkpoints/last --repo_id={label}`")
    if not (folder / "config.json").is_file():
        raise ScorerFolderError(f"The scorer {where} has no config.json, so it is not a saved prefflow scorer. "
                                f"{elsewhere}.")
    if not (folder / "model.safetensors").is_file():
        if pickles:
            raise ScorerFolderError(
                f"The scorer {where} holds no model.safetensors, only the pickle file(s) {pickles}. prefflow loads "
                "weights from safetensors only, since unpickling a file runs whatever code it holds; refusing to "
                "load it. Use the model.safetensors that lerobot-train wrote (checkpoints/<step>/pretrained_model), "
                "or, only if you trust the file, load it once with torch and re-save it with "
                "`policy.save_pretrained(<dir>)`.")
        raise ScorerFolderError(f"The scorer {where} has no model.safetensors. {elsewhere}.")
    if pickles:
        logger.warning("prefflow: the scorer %s holds pickle file(s) %s: ignored, never read (a scorer is config.json, "
                       "model.safetensors and its processors). Delete them.", where, pickles)
    if processors:
        missing = _processor_files_missing(folder)
        if missing:
            raise ScorerFolderError(
                f"The scorer {where} lacks its processors: {', '.join(missing)}. They hold the base's normalisation "
                f"statistics and the chunk normaliser the scorer was trained with, so it cannot run without them. "
                f"{elsewhere}.")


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
