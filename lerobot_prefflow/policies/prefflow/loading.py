"""`load_scorer`: a trained scorer with its base and processors, from a local folder or the Hub, in one call."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from lerobot.policies.factory import make_pre_post_processors

from ...guidance_config import FLAT_FIELDS
from ...hub.download import check_scorer_folder, download_scorer
from .configuration_prefflow import PrefflowConfig
from .modeling_prefflow import PrefflowPolicy


def load_scorer(repo_id_or_path: str | Path, *, revision: str | None = None, base_path: str | None = None,
                base_revision: str | None = None, device: str | None = None, **config_overrides):
    """(policy, preprocessor, postprocessor) of a scorer, everything at `revision` (config, weights, processors),
    its base from the recorded reference or `base_path`/`base_revision`."""
    source = str(repo_id_or_path)
    from_hub = not Path(source).is_dir()
    folder = download_scorer(source, revision) if from_hub else Path(source)
    check_scorer_folder(folder, source, revision, processors=True, from_hub=from_hub)  # before any weights load
    config = PrefflowConfig.from_pretrained(folder)  # migrates an older config.json
    if base_path is not None:
        config.base_path, config.base_revision = str(base_path), base_revision
    elif base_revision is not None:
        config.base_revision = base_revision
    if device is not None:
        config.device = device
    for key, value in config_overrides.items():
        if key in FLAT_FIELDS:
            raise TypeError(f"load_scorer: `{key}` is now `guidance={{'{FLAT_FIELDS[key]}': ...}}` (docs/flags.md).")
        if key == "guidance" and isinstance(value, dict):  # some GuidanceConfig fields, the others as loaded
            value = dataclasses.replace(config.guidance, **value)
        setattr(config, key, value)
    config.pretrained_path = folder
    policy = PrefflowPolicy.from_pretrained(folder, config=config, hub_source=source, scorer_checked=True,
                                            **({"revision": revision} if revision else {}))
    pre, post = make_pre_post_processors(config, pretrained_path=str(folder),
                                         preprocessor_overrides={"device_processor": {"device": str(config.device)}})
    return policy, pre, post
