"""Find, load and fingerprint the frozen base policy that a `prefflow` scorer guides, and load its processors.

A scorer is only meaningful on the exact base it was trained against (it reads that base's conditioning tokens and
its normalised action space), so the base is referenced by path or Hub id + revision, loaded strictly, checked
against the file it came from, and fingerprinted by the SHA-256 of its `model.safetensors`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import safe_open

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import rename_legacy_vision_model_keys
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)

from .atomic import write_text
from .backbones.registry import SUPPORTED_TYPES, backbone_family

BASE_WEIGHTS = "model.safetensors"
# Only these are read from a base or scorer repo: never a pickle.
SAFE_FILE_PATTERNS = ["*.json", "*.safetensors", "*.md", "tokenizer/*", "*.model", "*.txt"]


class BaseResolutionError(RuntimeError):
    """The base checkpoint a scorer needs cannot be found or is not the one the scorer was trained on."""


@dataclass(frozen=True)
class ResolvedBase:
    path: Path  # a local folder holding config.json, model.safetensors and the processor files
    reference: str  # what the user gave (path or Hub id)
    revision: str | None
    commit: str | None = None  # the Hub commit the snapshot came from (None for a local folder)


def hub_offline() -> bool:
    from huggingface_hub import constants

    return bool(constants.HF_HUB_OFFLINE) or os.environ.get("HF_HUB_OFFLINE", "0").upper() in ("1", "ON", "YES", "TRUE")


def looks_like_hub_id(reference: str | os.PathLike | None) -> bool:
    """`user/name` (or `name`) that is not an existing local path and not path-like."""
    if reference is None:
        return False
    text = str(reference)
    if not text or text.startswith((".", "/", "~")) or Path(text).expanduser().exists():
        return False
    return re.fullmatch(r"[A-Za-z0-9][\w.-]*(/[\w.-]+)?", text) is not None and text.count("/") <= 1


def describe_base(reference: str | None, revision: str | None = None, fingerprint: str | None = None) -> str:
    """How a user should read the base a scorer needs, for error messages and the model card."""
    text = f"`{reference}`" if reference else "(no base recorded)"
    if revision:
        text += f" at revision `{revision}`"
    if fingerprint:
        text += f" (weights {fingerprint})"
    return text


def local_copy_hint(reference: str | None, revision: str | None = None) -> str:
    """The two ways to give a scorer its base: download it into the Hub cache, or point at a local copy."""
    hint = ("Point the scorer at a local copy of that checkpoint (its `pretrained_model` folder) with "
            "`--policy.base_path=/path/to/base` (lerobot-eval, lerobot-train) or `load_scorer(..., base_path=...)`")
    if looks_like_hub_id(reference):
        rev = f" --revision {revision}" if revision else ""
        hint = (f"Download it once while online (`hf download {reference}{rev} --include '*.json' "
                f"'*.safetensors'`), or p" + hint[1:])
    return hint + "."


def fingerprint_mismatch_message(expected: str, found: str, reference: str | None,
                                 revision: str | None = None, recorded: str | None = None) -> str:
    """The error for a base whose weights are not the ones the scorer was trained on."""
    where = describe_base(reference, revision)
    needed = f" It was trained on {describe_base(recorded, None, expected)}." if recorded and recorded != reference \
        else ""
    return (
        f"Base fingerprint mismatch: this scorer was trained on a base with weights {expected}, but the base at "
        f"{where} has weights {found}.{needed} A scorer reads its base's tokens and normalised actions, so on "
        f"another base its guidance is meaningless. {local_copy_hint(recorded or reference, None)} Only if you know "
        "the two bases are equivalent, pass `--policy.allow_base_mismatch=true`."
    )


def resolve_base(reference: str | os.PathLike | None, revision: str | None = None) -> ResolvedBase:
    """Return a local folder for `reference`: an existing directory, or a Hub snapshot (cache-first).

    Honours `HF_HUB_OFFLINE=1`: a Hub id then resolves only from the local cache.
    """
    if reference is None or str(reference) == "":
        raise BaseResolutionError(
            "prefflow needs a frozen base policy: pass `--policy.base_path=<checkpoint folder or Hub id>` of a "
            "pi05, pi0 or SmolVLA policy (for example the `pretrained_model` folder of a lerobot-train checkpoint)."
        )
    local = Path(reference).expanduser()
    if local.is_dir():
        if not (local / "config.json").is_file() or not (local / BASE_WEIGHTS).is_file():
            raise BaseResolutionError(
                f"Base folder {local} has no config.json + {BASE_WEIGHTS}. Point `--policy.base_path` at the "
                "`pretrained_model` folder of a checkpoint (e.g. outputs/train/<run>/checkpoints/last/pretrained_model)."
            )
        return ResolvedBase(local.resolve(), str(reference), revision)
    if local.exists():
        raise BaseResolutionError(f"Base path {reference} is not a folder. Point it at a checkpoint folder.")
    if not looks_like_hub_id(reference):
        raise BaseResolutionError(
            f"The base folder {describe_base(str(reference), revision)} does not exist on this machine (a scorer "
            f"records the local path its base had when it was trained). {local_copy_hint(str(reference))}"
        )

    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HFValidationError, LocalEntryNotFoundError

    try:
        # Offline, say so explicitly: huggingface_hub only consults the cache for a pinned commit when
        # `local_files_only` is set (otherwise it tries to list the commit's files on the Hub and fails).
        folder = snapshot_download(str(reference), revision=revision, allow_patterns=SAFE_FILE_PATTERNS,
                                   local_files_only=hub_offline())
    except (LocalEntryNotFoundError, HFValidationError, OSError) as err:
        offline = hub_offline()
        hint = (
            "HF_HUB_OFFLINE is set and the base is not in the local Hub cache; download it once online "
            "(`hf download " + str(reference) + "`) or"
            if offline
            else "Check the id and revision, log in with `hf auth login` if it is private, or"
        )
        raise BaseResolutionError(
            f"Could not resolve base `{reference}` (revision {revision or 'main'}): {err}. {hint} point "
            "`--policy.base_path` at a local copy of the checkpoint."
        ) from err
    folder = Path(folder)
    commit = folder.name if folder.parent.name == "snapshots" else None
    return ResolvedBase(folder, str(reference), revision, commit)


def _fingerprint_cache() -> Path:
    return Path(os.environ.get("PREFFLOW_CACHE", Path.home() / ".cache" / "lerobot-prefflow")) / "fingerprints.json"


def fingerprint_weights(weights_file: Path) -> str:
    """SHA-256 of the weights file.

    Hub LFS blobs are named by their SHA-256, so a file from the Hub cache costs nothing; a local file is hashed
    once and remembered by (path, size, mtime), since a real pi05 is ~14 GB.
    """
    blob = Path(weights_file).resolve()
    if blob.parent.name == "blobs" and len(blob.name) == 64:
        return "sha256:" + blob.name
    stat = blob.stat()
    key = f"{blob}:{stat.st_size}:{stat.st_mtime_ns}"
    cache_file = _fingerprint_cache()
    try:
        cache = json.loads(cache_file.read_text())
    except (OSError, ValueError):
        cache = {}
    if key in cache:
        return cache[key]
    digest = hashlib.sha256()
    with open(blob, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 24), b""):
            digest.update(block)
    fingerprint = "sha256:" + digest.hexdigest()
    if stat.st_size > 1 << 28:  # only worth remembering for big files
        try:
            cache[key] = fingerprint
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            write_text(cache_file, json.dumps(cache))
        except OSError:
            pass
    return fingerprint


def supported_base_config(config: PreTrainedConfig) -> PreTrainedConfig:
    """The base's config if an adapter (`backbones/registry.py`) guides it, else an error naming the supported
    types; refuses the options under which the base's actions are not the flow's sample (see each check)."""
    family = backbone_family(config)
    if family is None:
        raise BaseResolutionError(
            f"prefflow guides LeRobot flow-matching policies of type {', '.join(SUPPORTED_TYPES)}; the base is a "
            f"`{config.type}` policy. Train or pick a checkpoint of one of those types as the base."
        )
    if getattr(config, "use_relative_actions", False):
        raise BaseResolutionError(
            f"prefflow does not support {family} bases trained with `use_relative_actions=true`.")
    for flag in ("use_visual_memory", "use_proprioceptive_memory"):
        if getattr(config, flag, False):
            raise BaseResolutionError(f"prefflow does not support pi05 memory (MEM); the base sets `{flag}=true`.")
    if family == "smolvla":
        if config.adapt_to_pi_aloha:  # SmolVLA then remaps the sampled actions, outside the guided flow
            raise BaseResolutionError("prefflow does not support SmolVLA bases with `adapt_to_pi_aloha=true`.")
        if not config.use_cache:
            raise BaseResolutionError("prefflow needs SmolVLA's prefix KV cache: the base sets `use_cache=false`; "
                                      "load it with `use_cache=true` (same weights, same actions).")
    return config


def _verify_loaded(policy: PreTrainedPolicy, weights_file: Path) -> None:
    """Refuse a base whose weights did not load (pi05's from_pretrained falls back to random init silently)."""
    state = policy.state_dict()
    with safe_open(str(weights_file), framework="pt") as fh:
        file_keys = list(fh.keys())
        if not file_keys:
            raise BaseResolutionError(f"{weights_file} holds no tensors.")
        # Name the file's tensors as loading did: LeRobot's load hook renames SigLIP keys saved before
        # transformers 5.6 (`vision_tower.vision_model.*` -> `vision_tower.*`), and pi05 prefixes "model.".
        loaded_as = {key: key for key in file_keys}
        rename_legacy_vision_model_keys(policy, loaded_as, "")
        loaded_as = {file_key: new for new, file_key in loaded_as.items()}
        probe = file_keys[:: max(1, len(file_keys) // 8)] + [file_keys[-1]]
        for key in probe:
            name = loaded_as[key]
            model_key = name if name in state else f"model.{name}"
            if model_key not in state:
                continue  # renamed by pi05's key fixer; the other probes decide
            if not torch.equal(state[model_key].detach().cpu().to(torch.float32),
                               fh.get_tensor(key).to(torch.float32)):
                raise BaseResolutionError(
                    f"The base policy's weights do not match {weights_file} (tensor `{key}` differs): its "
                    "from_pretrained returned a randomly initialised model. Check that the checkpoint is complete."
                )
        matched = sum((n in state) or (f"model.{n}" in state) for n in loaded_as.values())
    if matched < 0.9 * len(state):
        raise BaseResolutionError(
            f"Only {matched} of the base policy's {len(state)} tensors are in {weights_file}: the base would run with "
            "random weights. Check that the checkpoint matches its config."
        )


def load_frozen_base(resolved: ResolvedBase, device: str | torch.device | None = None) -> PreTrainedPolicy:
    """Load the base policy strictly, verify its weights, freeze it and put it in eval mode."""
    from lerobot.policies.factory import get_policy_class

    config = supported_base_config(PreTrainedConfig.from_pretrained(resolved.path))
    if device is not None:
        config.device = str(device)
    policy_cls = get_policy_class(config.type)
    # pi05's OpenPI loader prints progress and swallows load failures (a random model); we check the result below.
    logging.getLogger(__name__).info("loading frozen base %s from %s", config.type, resolved.path)
    try:
        policy = policy_cls.from_pretrained(resolved.path, config=config, strict=True)
    except RuntimeError as err:  # LeRobot's strict native loader (pi05_small, pi0_small): keys that do not match
        summary = str(err).splitlines()[0][:300]
        raise BaseResolutionError(
            f"The base's weights in {resolved.path / BASE_WEIGHTS} do not match its config ({config.type}): {summary} "
            "Refusing to run a randomly initialised base; check that the checkpoint is complete and matches its "
            "config.json.") from err
    _verify_loaded(policy, resolved.path / BASE_WEIGHTS)
    policy.requires_grad_(False)
    policy.eval()
    return policy


def load_base_processors(resolved: ResolvedBase) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """The base checkpoint's saved pre/post-processors, loaded as lerobot-eval would load them."""
    pre = PolicyProcessorPipeline.from_pretrained(
        resolved.path, config_filename="policy_preprocessor.json",
        to_transition=batch_to_transition, to_output=transition_to_batch,
    )
    post = PolicyProcessorPipeline.from_pretrained(
        resolved.path, config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action,
    )
    return pre, post
