"""Publishing a scorer: what may be uploaded (the scorer only, never base weights) and the upload itself."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from ..base import BASE_WEIGHTS, BaseResolutionError, looks_like_hub_id, resolve_base

logger = logging.getLogger(__name__)

UPLOAD_PATTERNS = ["*.json", "*.safetensors", "README.md"]
# A scorer's tensors all live under `scorer.`; anything else (or a huge file) means base weights leaked in.
SCORER_PREFIX = "scorer."
MAX_SCORER_BYTES = 512 * 1024**2


class PushError(RuntimeError):
    """A scorer cannot be published (no repo id, no credentials, not scorer-only, Hub refused)."""


def require_repo_id(repo_id: str | None) -> str:
    if not repo_id:
        raise PushError("No Hub repo id to push the scorer to: pass `--policy.repo_id=<user>/<scorer>` "
                        "(lerobot-train) or `--repo_id=<user>/<scorer>` (prefflow-push).")
    if not looks_like_hub_id(repo_id) or "/" not in repo_id:
        raise PushError(f"`{repo_id}` is not a Hub repo id; use the form <user or org>/<name>.")
    return repo_id


def require_token(token: str | None = None) -> str:
    from huggingface_hub import get_token

    token = token or get_token()
    if not token:
        raise PushError("Not logged in to the Hugging Face Hub, so the scorer cannot be pushed. Log in with "
                        "`hf auth login` (or set HF_TOKEN to a token with write access), then push the saved "
                        "checkpoint with `prefflow-push <output_dir>/checkpoints/last --repo_id=<user>/<scorer>`.")
    return token


def check_scorer_only(folder: Path) -> None:
    """Refuse to upload anything but a scorer: every tensor under `scorer.`, a small file, no other weights."""
    from safetensors import safe_open

    weights = folder / BASE_WEIGHTS
    if not weights.is_file():
        raise PushError(f"{folder} has no {BASE_WEIGHTS}: not a saved prefflow scorer.")
    if weights.stat().st_size > MAX_SCORER_BYTES:
        raise PushError(f"{weights} is {weights.stat().st_size / 1024**3:.1f} GB: a scorer is a few MB, so this "
                        "holds base weights. Refusing to upload them.")
    try:
        with safe_open(str(weights), framework="pt") as fh:
            foreign = [k for k in fh.keys() if not k.startswith(SCORER_PREFIX)]
    except Exception as err:  # noqa: BLE001  (safetensors raises its own error type for a cut-short file)
        raise PushError(f"{weights} cannot be read ({type(err).__name__}: {err}): it is cut short or damaged. A "
                        "run killed, or out of disk space, while saving a checkpoint leaves such a file; "
                        "`checkpoints/last` points at the latest complete checkpoint.") from err
    if foreign:
        raise PushError(f"{weights} holds tensors outside the scorer ({foreign[:3]}...): refusing to upload base "
                        "weights.")
    config = json.loads((folder / "config.json").read_text())
    if config.get("type") != "prefflow":
        raise PushError(f"{folder}/config.json is a `{config.get('type')}` policy, not a prefflow scorer.")
    if not config.get("base_fingerprint"):
        raise PushError(f"{folder}/config.json records no base_fingerprint; the scorer could not be checked "
                        "against its base when loaded.")


def finalize_staged(folder: Path) -> dict:
    """Keep only uploadable files, pin a Hub base to the commit it resolves to, check scorer-only."""
    from huggingface_hub.utils import filter_repo_objects

    keep = set(filter_repo_objects([p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()],
                                   allow_patterns=UPLOAD_PATTERNS))
    for path in sorted(folder.rglob("*"), reverse=True):
        rel = path.relative_to(folder).as_posix()
        if path.is_file() and rel not in keep:
            path.unlink()
        elif path.is_dir() and not any(path.iterdir()):
            path.rmdir()
    config_file = folder / "config.json"
    config = json.loads(config_file.read_text())
    if looks_like_hub_id(config.get("base_path")):
        revision = config.get("base_revision")
        try:
            resolved = resolve_base(config["base_path"], revision)
        except BaseResolutionError as err:
            logger.warning("prefflow: could not pin the base revision (%s); keeping `%s`.", err, revision)
        else:
            if resolved.commit and resolved.commit != revision:
                logger.info("prefflow: pinning base %s revision %s -> commit %s", config["base_path"], revision,
                            resolved.commit)
                config["base_revision"] = resolved.commit
                config_file.write_text(json.dumps(config, indent=4))
    else:
        logger.warning(
            "prefflow: the scorer's base is the local folder `%s`; whoever loads it must pass "
            "`--policy.base_path=<their copy>`. Publish the base on the Hub and push with "
            "`prefflow-push ... --base_path=<user>/<base>` to make the reference portable.", config.get("base_path"))
    check_scorer_only(folder)
    return config


def upload_scorer_folder(folder: Path, repo_id: str, *, token: str | None = None, private: bool | None = None,
                         branch: str | None = None, commit_message: str | None = None, create_pr: bool | None = None):
    """Create the repo (and branch) and upload the staged folder in one commit, with clear errors."""
    from huggingface_hub import HfApi
    from huggingface_hub.errors import HfHubHTTPError, OfflineModeIsEnabled

    api = HfApi(token=token)
    try:
        repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
        if branch:
            api.create_branch(repo_id=repo_id, branch=branch, exist_ok=True)
        return api.upload_folder(
            repo_id=repo_id, repo_type="model", folder_path=folder, revision=branch, create_pr=create_pr,
            commit_message=commit_message or "Upload PreferenceFlow scorer (scorer only, no base weights)",
            allow_patterns=UPLOAD_PATTERNS,
        )
    except OfflineModeIsEnabled as err:
        raise PushError("HF_HUB_OFFLINE=1 is set, so nothing can be pushed. Unset it and rerun "
                        f"`prefflow-push <checkpoint> --repo_id={repo_id}`.") from err
    except HfHubHTTPError as err:
        status = getattr(getattr(err, "response", None), "status_code", None)
        if status in (401, 403):
            raise PushError(f"The Hub refused the push to `{repo_id}` ({status}): log in with `hf auth login` using "
                            "a token with write access to that user or organisation.") from err
        raise PushError(f"Pushing to `{repo_id}` failed: {err}") from err


def scorer_file_set(folder: Path) -> list[str]:
    from huggingface_hub.utils import filter_repo_objects

    return sorted(filter_repo_objects([p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()],
                                      allow_patterns=UPLOAD_PATTERNS))
