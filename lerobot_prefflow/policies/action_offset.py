"""A fixed action offset as a LeRobot postprocessor step, and checkpoints that deploy it.

Table IV's *constant correction* is the frozen base plus one offset on every action (experiments/controls.py
computes it: the mean human − robot action difference of a pairs dataset, in the base's normalised action units,
times a scale chosen on validation). As a step of the policy's saved postprocessor (`policy_postprocessor.json`)
it needs no wrapper around a loaded policy, so anything that loads a checkpoint the LeRobot way deploys it:
`lerobot-eval --policy.path=…`, `lerobot-rollout`, a policy server.

`write_constant_correction_checkpoint` writes such a checkpoint from a base's or a scorer's. The step sits right
before the postprocessor's first (un)normaliser step, where the actions are still in the policy's normalised units:
adding `scale · offset` to each action there is adding it to every action of each chunk before unnormalising, which
is what `experiments.controls.ConstantCorrection` does in-process (both call `add_action_offset`).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    PolicyAction,
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import ACTION, POLICY_POSTPROCESSOR_DEFAULT_NAME

from ..atomic import partial_sibling, remove_stale_partials, replace_folder

ACTION_OFFSET_STEP = "prefflow_action_offset"
POSTPROCESSOR_FILE = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json"
CONFIG_FILES = ("config.json", "train_config.json")  # train_config.json holds the policy's config under "policy"


def add_action_offset(action: torch.Tensor, offset: list[float], scale: float = 1.0) -> torch.Tensor:
    """`action` (…, A) with `scale · offset` (A,) added to every action, in `action`'s dtype and device."""
    return action + scale * torch.as_tensor(offset, dtype=action.dtype, device=action.device)


@ProcessorStepRegistry.register(name=ACTION_OFFSET_STEP)
@dataclass
class ActionOffsetProcessorStep(PolicyActionProcessorStep):
    """Add `scale · offset` to every action, in the units the actions have where the step sits (before the
    unnormaliser: the policy's normalised action units). `offset` holds one value per action dim."""

    offset: list[float] = field(default_factory=list)
    scale: float = 1.0

    def __post_init__(self):
        values = list(self.offset) if isinstance(self.offset, list | tuple) else None
        if not values or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                                 for v in values):
            raise ValueError(f"prefflow: the action offset must be a non-empty list of finite numbers, one per action "
                             f"dim (normalised action units), got {self.offset!r}.")
        if isinstance(self.scale, bool) or not isinstance(self.scale, numbers.Real) or not math.isfinite(self.scale):
            raise ValueError(f"prefflow: the action offset's scale must be a finite number, got {self.scale!r}.")
        self.offset, self.scale = [float(v) for v in values], float(self.scale)

    def action(self, action: PolicyAction) -> PolicyAction:
        if action.shape[-1] != len(self.offset):
            raise ValueError(
                f"prefflow: the action offset (`{ACTION_OFFSET_STEP}` in {POSTPROCESSOR_FILE}) has "
                f"{len(self.offset)} values but the policy's actions have {action.shape[-1]} dims. Give one offset "
                "per action dim: write the checkpoint again with `write_constant_correction_checkpoint(source, "
                f"out_dir, offset=<{action.shape[-1]} values>, scale)`, or fix the step's `offset` in that file.")
        return add_action_offset(action, self.offset, self.scale)

    def get_config(self) -> dict[str, Any]:
        return {"offset": list(self.offset), "scale": self.scale}

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
                           ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features  # same shapes, same types


def insert_action_offset(pipeline: PolicyProcessorPipeline, step: ActionOffsetProcessorStep) -> int:
    """Put `step` right before `pipeline`'s first unnormaliser (in place); returns its index."""
    if any(isinstance(s, ActionOffsetProcessorStep) for s in pipeline.steps):
        raise ValueError("prefflow: this postprocessor already adds an action offset; write the constant correction "
                         "from the checkpoint it was made from, not over another one.")
    index = next((i for i, s in enumerate(pipeline.steps) if isinstance(s, UnnormalizerProcessorStep)), None)
    if index is None:
        raise ValueError("prefflow: the postprocessor has no unnormaliser step, so its actions have no normalised "
                         "units to add the offset in; use a checkpoint saved by lerobot-train.")
    pipeline.steps.insert(index, step)
    return index


def _action_dim(config: dict) -> int | None:
    shape = (config.get("output_features") or {}).get(ACTION, {}).get("shape")
    return int(shape[-1]) if shape else None


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)  # the weights are never rewritten in place: a hard link is a copy that costs nothing
    except OSError:
        shutil.copy2(src, dst)


def write_constant_correction_checkpoint(source: str | Path, out_dir: str | Path, offset: list[float],
                                         scale: float = 1.0) -> Path:
    """`out_dir`: the checkpoint `source` (a base's or a prefflow scorer's, e.g. lerobot-train's
    `pretrained_model`) whose postprocessor adds `scale · offset` (normalised action units, one value per action
    dim) to every action before unnormalising it. A config with an `inference_mode` (prefflow's) is set to `base`:
    the constant correction is the frozen base and the offset, no scorer.

    Loadable by `lerobot-eval --policy.path=<out_dir>` with this plugin installed. Built in a hidden sibling and
    moved into place when complete, so a crash leaves no half-written `out_dir`; an existing `out_dir` is replaced.
    The weights are hard links to `source`'s (copies across filesystems)."""
    source, out_dir = Path(source).resolve(), Path(out_dir)
    if not (source / "config.json").is_file() or not (source / POSTPROCESSOR_FILE).is_file():
        raise FileNotFoundError(f"{source} has no config.json and {POSTPROCESSOR_FILE}: pass a checkpoint folder "
                                "saved by lerobot-train (its `pretrained_model`).")
    step = ActionOffsetProcessorStep(offset=list(offset), scale=scale)  # validates
    dim = _action_dim(json.loads((source / "config.json").read_text()))
    if dim is not None and dim != len(step.offset):
        raise ValueError(f"prefflow: the constant correction has {len(step.offset)} values but {source} acts in "
                         f"{dim} dims; give one offset per action dim.")
    post = PolicyProcessorPipeline.from_pretrained(source, config_filename=POSTPROCESSOR_FILE,
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    insert_action_offset(post, step)
    # The old postprocessor's files are written anew below (its state files are named by step index).
    old = {POSTPROCESSOR_FILE} | {s["state_file"] for s in json.loads((source / POSTPROCESSOR_FILE).read_text())["steps"]
                                  if s.get("state_file")}
    remove_stale_partials(out_dir)
    tmp = partial_sibling(out_dir)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for src in sorted(source.iterdir()):
            if src.name in old:
                continue
            if src.name in CONFIG_FILES:
                cfg = json.loads(src.read_text())
                policy = cfg.get("policy") if src.name == "train_config.json" else cfg
                if isinstance(policy, dict) and "inference_mode" in policy:
                    policy["inference_mode"] = "base"
                (tmp / src.name).write_text(json.dumps(cfg, indent=4))
            elif src.is_dir():
                shutil.copytree(src, tmp / src.name, copy_function=_link_or_copy)
            else:
                _link_or_copy(str(src), str(tmp / src.name))
        post.save_pretrained(tmp, config_filename=POSTPROCESSOR_FILE)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return replace_folder(tmp, out_dir)
