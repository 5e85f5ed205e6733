"""Scorer folders that must not load: weights only as a pickle, processors missing, another base named in the config,
base weights changed since training. Each is refused before any weights load (neither the base's nor the
scorer's), with a message that names the problem and the fix; a pickle beside the safetensors is never read.

A scorer "repo" is a local folder (what `load_scorer(<dir>)` and `lerobot-eval --policy.path=<dir>` read) or a
Hub snapshot laid out in an offline Hugging Face cache (`tests/test_hub.py::write_hub_cache`), what
`--policy.path=<user>/<scorer>` reads. See docs/reliability.md."""

from __future__ import annotations

import json
import logging
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from huggingface_hub import constants
from safetensors.torch import load_file, save_file

from lerobot_prefflow import load_scorer
from lerobot_prefflow.base import BaseResolutionError, fingerprint_weights
from lerobot_prefflow.hub.download import ScorerFolderError
from lerobot_prefflow.policies import frozen_base
from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

from ..test_hub import folder_files, write_hub_cache

PAIRS_REPO = "local/prefflow_pairs_synthetic"


@pytest.fixture(scope="module")
def scorer(tmp_path_factory, policy, processors) -> Path:
    """A saved scorer with its processors, as lerobot-train's `pretrained_model` holds it."""
    folder = tmp_path_factory.mktemp("scorer") / "pretrained_model"
    policy.save_pretrained(folder)
    for processor in processors:
        processor.save_pretrained(folder)
    return folder


@pytest.fixture
def copy_of(scorer, tmp_path):
    def make(name: str = "scorer") -> Path:
        return Path(shutil.copytree(scorer, tmp_path / name))

    return make


@pytest.fixture
def nothing_loads(monkeypatch):
    """Tripwires: loading the base's weights, the scorer's weights or any pickle fails the test."""
    def refuse(what):
        def raise_(*args, **kwargs):
            raise AssertionError(f"{what} was loaded before the refusal")

        return raise_

    monkeypatch.setattr(frozen_base, "load_frozen_base", refuse("the base"))
    monkeypatch.setattr(PrefflowPolicy, "_load_weight_files", classmethod(refuse("the scorer's weights")))
    monkeypatch.setattr(torch, "load", refuse("a pickle (torch.load)"))
    monkeypatch.setattr(pickle, "load", refuse("a pickle"))
    monkeypatch.setattr(pickle, "loads", refuse("a pickle"))


@pytest.fixture
def offline_cache(tmp_path, monkeypatch) -> Path:
    cache = tmp_path / "hf_cache"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    return cache


def both_loaders(folder: Path):
    """load_scorer(<dir>) and PrefflowPolicy.from_pretrained(<dir>) (what lerobot-eval's make_policy calls)."""
    return [lambda: load_scorer(folder), lambda: PrefflowPolicy.from_pretrained(folder)]


def edit_config(folder: Path, **changes) -> None:
    config = json.loads((folder / "config.json").read_text())
    config.update(changes)
    (folder / "config.json").write_text(json.dumps(config, indent=4))


# ------------------------------------------------------------------------------------------------------------------
# Pickles
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["pytorch_model.bin", "model.pt", "scorer.pkl"])
def test_weights_only_as_a_pickle_are_refused(copy_of, nothing_loads, name):
    folder = copy_of()
    weights = load_file(str(folder / "model.safetensors"))
    (folder / "model.safetensors").unlink()
    (folder / name).write_bytes(pickle.dumps(weights))
    for load in both_loaders(folder):
        with pytest.raises(ScorerFolderError) as err:
            load()
        message = str(err.value)
        assert f"no model.safetensors, only the pickle file(s) ['{name}']" in message
        assert "safetensors only" in message and "unpickling a file runs whatever code it holds" in message
        assert "checkpoints/<step>/pretrained_model" in message and "save_pretrained" in message  # the fixes


def test_a_pickle_beside_the_safetensors_is_never_read(copy_of, monkeypatch, caplog):
    folder = copy_of()
    (folder / "training_args.bin").write_bytes(pickle.dumps({"x": 1}))
    (folder / "extra").mkdir()
    (folder / "extra" / "optimizer.pt").write_bytes(pickle.dumps({"y": 2}))
    for target, name in ((torch, "load"), (pickle, "load"), (pickle, "loads")):
        monkeypatch.setattr(target, name, lambda *a, **k: (_ for _ in ()).throw(AssertionError("a pickle loaded")))
    with caplog.at_level(logging.WARNING):
        policy, pre, post = load_scorer(folder)
    assert "['extra/optimizer.pt', 'training_args.bin']" in caplog.text and "ignored, never read" in caplog.text
    saved = load_file(str(folder / "model.safetensors"))
    for key, value in policy.scorer.state_dict().items():
        assert torch.equal(value, saved[f"scorer.{key}"])


# ------------------------------------------------------------------------------------------------------------------
# Missing files
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("remove", ["policy_preprocessor.json", "policy_postprocessor.json", "state file"])
def test_missing_processors_are_refused_by_load_scorer(copy_of, nothing_loads, remove):
    folder = copy_of()
    if remove == "state file":
        steps = json.loads((folder / "policy_preprocessor.json").read_text())["steps"]
        remove = next(step["state_file"] for step in steps if step.get("state_file"))
    (folder / remove).unlink()
    with pytest.raises(ScorerFolderError) as err:
        load_scorer(folder)
    message = str(err.value)
    assert f"lacks its processors: {remove}" in message and "normalisation statistics" in message
    assert "checkpoints/last/pretrained_model" in message  # the fix for a local folder


def test_a_hub_scorer_without_its_processors_is_refused_naming_prefflow_push(scorer, offline_cache, nothing_loads,
                                                                            pairs_dir):
    """A publish cut off between lerobot-train 0.7's commits (scorer first, processors later) leaves this on the
    Hub; lerobot-eval --policy.path=<id> is refused before the base loads, and told how to publish it whole."""
    files = {name: data for name, data in folder_files(scorer).items() if not name.startswith("policy_")}
    write_hub_cache(offline_cache, "dave/scorer", files, "e" * 40, ("main",))
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    cfg = PreTrainedConfig.from_pretrained("dave/scorer")
    cfg.pretrained_path = Path("dave/scorer")
    with pytest.raises(ScorerFolderError) as err:
        make_policy(cfg, ds_meta=LeRobotDatasetMetadata(PAIRS_REPO, root=pairs_dir))
    message = str(err.value)
    assert "The scorer `dave/scorer`" in message and "policy_preprocessor.json, policy_postprocessor.json" in message
    assert "publish was probably cut off" in message
    assert "prefflow-push <output_dir>/checkpoints/last --repo_id=dave/scorer" in message
    with pytest.raises(ScorerFolderError, match="lacks its processors"):
        load_scorer("dave/scorer")


def test_no_config_or_no_weights_is_refused(copy_of, nothing_loads):
    folder = copy_of()
    (folder / "model.safetensors").unlink()
    for load in both_loaders(folder):
        with pytest.raises(ScorerFolderError, match="has no model.safetensors. Point at the `pretrained_model` folder"):
            load()
    (folder / "config.json").unlink()
    with pytest.raises(ScorerFolderError, match="has no config.json, so it is not a saved prefflow scorer"):
        load_scorer(folder)


# ------------------------------------------------------------------------------------------------------------------
# Another base
# ------------------------------------------------------------------------------------------------------------------
def test_a_config_naming_another_base_is_refused_before_the_base_loads(copy_of, other_base_dir, base_dir,
                                                                       nothing_loads):
    folder = copy_of()
    recorded = json.loads((folder / "config.json").read_text())["base_fingerprint"]
    assert recorded == fingerprint_weights(base_dir / "model.safetensors")
    edit_config(folder, base_path=str(other_base_dir))
    for load in both_loaders(folder):
        with pytest.raises(BaseResolutionError) as err:
            load()
        message = str(err.value)
        assert "Base fingerprint mismatch" in message and recorded in message and str(other_base_dir) in message
        assert fingerprint_weights(other_base_dir / "model.safetensors") in message
        assert "--policy.base_path=" in message and "allow_base_mismatch" in message  # the fix, and the way around


def test_base_weights_changed_since_training_are_refused_before_they_load(copy_of, base_dir, tmp_path,
                                                                         nothing_loads):
    """The same base folder, retrained or edited in place after the scorer was trained on it."""
    base = Path(shutil.copytree(base_dir, tmp_path / "base_edited"))
    tensors = load_file(str(base / "model.safetensors"))
    first = sorted(tensors)[0]
    tensors[first] = tensors[first] + 1e-3
    save_file(tensors, str(base / "model.safetensors"))
    folder = copy_of()
    edit_config(folder, base_path=str(base))
    for load in both_loaders(folder):
        with pytest.raises(BaseResolutionError) as err:
            load()
        assert "Base fingerprint mismatch" in str(err.value) and str(base) in str(err.value)
        assert fingerprint_weights(base / "model.safetensors") in str(err.value)
    # load_scorer's base override is checked the same way
    with pytest.raises(BaseResolutionError, match="Base fingerprint mismatch"):
        load_scorer(copy_of("again"), base_path=base)


def test_an_intact_scorer_loads(scorer, base_dir):
    """The control: the same folder, untouched, loads with its processors (the tripwires above are not too eager)."""
    policy, pre, post = load_scorer(scorer)
    assert Path(policy.config.base_path) == base_dir and pre is not None and post is not None


def test_prefflow_push_refuses_a_checkpoint_without_its_processors(copy_of, tmp_path, capsys):
    """What a lerobot-train checkpoint cut off after its weights (a kill, a full disk) looks like: prefflow-push
    refuses to publish it, naming the files, rather than uploading a scorer nobody can load."""
    from lerobot_prefflow.scripts import prefflow_push

    folder = copy_of()
    (folder / "policy_postprocessor.json").unlink()
    with pytest.raises(SystemExit) as exit_info:
        prefflow_push.main([str(folder), "--dry_run", str(tmp_path / "staged"), "--no_metrics"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and f"{folder} lacks policy_postprocessor.json" in err
    assert "checkpoints/last" in err and not (tmp_path / "staged").exists()
