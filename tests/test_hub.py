"""Sharing scorers on the Hub, offline.

Only the network boundary is replaced: `HfApi.create_repo` / `create_branch` / `upload_folder` record what would be
uploaded (filtered exactly as `upload_folder` filters) into an in-memory "remote" repo. Loading goes through a real
Hugging Face cache layout (blobs / snapshots / refs) under a temp `HF_HUB_CACHE` with `HF_HUB_OFFLINE=1`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from huggingface_hub import HfApi, constants
from huggingface_hub.repocard import RepoCard
from huggingface_hub.utils import filter_repo_objects
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from lerobot_prefflow import load_scorer
from lerobot_prefflow.hub.card import render_model_card
from lerobot_prefflow.hub.upload import PushError
from lerobot_prefflow.policies.prefflow.publishing import publish_checkpoint, stage_checkpoint
from lerobot_prefflow.scripts import prefflow_push
from lerobot_prefflow.base import BaseResolutionError, fingerprint_weights

PAIRS_REPO = "local/prefflow_pairs_synthetic"
EXPECTED_FILES = {
    "README.md", "config.json", "model.safetensors", "train_config.json",
    "policy_preprocessor.json", "policy_preprocessor_step_5_prefflow_base_normalizer.safetensors",
    "policy_preprocessor_step_6_prefflow_chunk_normalizer.safetensors",
    "policy_postprocessor.json", "policy_postprocessor_step_1_prefflow_base_unnormalizer.safetensors",
    # no tokenizer/ folder: the small bases' tokenizer step rebuilds its tokenizer from code (save_artifacts)
}


class HubRecorder:
    """Stands in for the Hub's HTTP API: each upload_folder call becomes a commit of the files it would send."""

    def __init__(self):
        self.repos: dict[str, dict[str, bytes]] = {}
        self.commits: list[dict] = []
        self.created: list[dict] = []

    def install(self, monkeypatch):
        recorder = self

        def create_repo(api, repo_id, *, private=None, exist_ok=False, **kwargs):
            recorder.created.append({"repo_id": repo_id, "private": private, "token": api.token})
            recorder.repos.setdefault(repo_id, {})
            return SimpleNamespace(repo_id=repo_id)

        def create_branch(api, repo_id, *, branch, exist_ok=False, **kwargs):
            recorder.created.append({"repo_id": repo_id, "branch": branch})

        def upload_folder(api, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, revision=None,
                          commit_message=None, **kwargs):
            folder = Path(folder_path)
            names = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()]
            kept = list(filter_repo_objects(names, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns))
            files = {name: (folder / name).read_bytes() for name in kept}
            recorder.commits.append({"repo_id": repo_id, "files": files, "revision": revision,
                                     "message": commit_message, "token": api.token})
            recorder.repos.setdefault(repo_id, {}).update(files)
            return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"),
                                   oid=f"{len(recorder.commits):040x}")

        monkeypatch.setattr(HfApi, "create_repo", create_repo)
        monkeypatch.setattr(HfApi, "create_branch", create_branch)
        monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
        return self


def write_hub_cache(cache: Path, repo_id: str, files: dict[str, bytes], commit: str, refs: tuple[str, ...]) -> Path:
    """Lay `files` out exactly as huggingface_hub caches a snapshot (blobs named by content hash)."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    for name, data in files.items():
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.parent.mkdir(parents=True, exist_ok=True)
        blob.write_bytes(data)
        link = repo / "snapshots" / commit / name
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(blob, link.parent))
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    for ref in refs:
        (repo / "refs" / ref).write_text(commit)
    return repo / "snapshots" / commit


def folder_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture
def offline_cache(tmp_path, monkeypatch) -> Path:
    cache = tmp_path / "hf_cache"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    return cache


@pytest.fixture(scope="module")
def trained(tmp_path_factory, base_dir, pairs_dir):
    """A real `lerobot-train ... --policy.push_to_hub=true` (LeRobot's own main, in process), with the Hub
    recorded. Returns the recorder and the run's output dir."""
    monkeypatch = pytest.MonkeyPatch()
    out = tmp_path_factory.mktemp("run") / "out"
    try:
        recorder = HubRecorder().install(monkeypatch)
        # LeRobot 0.7's own card (the last commit) is validated by the Hub's YAML endpoint: offline, skip that call.
        monkeypatch.setattr(RepoCard, "validate", lambda self, *args, **kwargs: None)
        monkeypatch.setenv("HF_TOKEN", "hf_test_token")
        monkeypatch.setenv("PREFFLOW_CARD_METRIC_FRAMES", "64")
        monkeypatch.setattr(sys, "argv", [
            "lerobot-train", "--policy.type=prefflow", f"--policy.base_path={base_dir}",
            f"--dataset.repo_id={PAIRS_REPO}", f"--dataset.root={pairs_dir}", "--policy.device=cpu",
            "--policy.push_to_hub=true", "--policy.repo_id=alice/scorer", "--trackio.enable=false",
            "--num_workers=0", f"--output_dir={out}", "--steps=4", "--save_freq=4", "--batch_size=8",
        ])
        from lerobot.scripts.lerobot_train import main as train_main

        train_main()
    finally:
        monkeypatch.undo()
    return recorder, out


# -------------------------------------------------------------------------------------------------------------
def test_train_push_uploads_scorer_only_then_lerobots_card(trained, base_dir):
    """LeRobot 0.7's publish: our scorer-only commit with our card, the two processors, then LeRobot's card and
    train config (docs/hub.md says to run prefflow-push for our card)."""
    recorder, out = trained
    assert [c["repo_id"] for c in recorder.commits] == ["alice/scorer"] * 4
    model_commit, *processor_commits, card_commit = recorder.commits
    assert "README.md" in model_commit["files"] and all("README.md" not in c["files"] for c in processor_commits)
    assert set(card_commit["files"]) == {"README.md", "train_config.json"}
    assert model_commit["token"] == "hf_test_token"

    repo = recorder.repos["alice/scorer"]
    assert set(repo) == EXPECTED_FILES
    assert sum(len(v) for v in repo.values()) < 5 * 1024**2  # a few MB at most; the base alone is bigger here
    base_bytes = (base_dir / "model.safetensors").read_bytes()
    assert all(data != base_bytes for data in repo.values())

    model = Path(out) / "uploaded_model.safetensors"
    model.write_bytes(repo["model.safetensors"])
    with safe_open(str(model), framework="pt") as fh:
        assert fh.keys() and all(k.startswith("scorer.") for k in fh.keys())
    config = json.loads(repo["config.json"])
    assert config["type"] == "prefflow"
    assert config["base_path"] == str(base_dir)
    assert config["base_fingerprint"] == fingerprint_weights(base_dir / "model.safetensors")

    ours = model_commit["files"]["README.md"].decode()
    assert "PreferenceFlow" in ours and config["base_fingerprint"] in ours
    assert "| scored steps K | 10 |" in ours and "| λ_zero (zero-gradient loss weight) | 0.1 |" in ours
    assert "lerobot-eval --policy.path=alice/scorer" in ours
    final = repo["README.md"].decode()
    assert final == card_commit["files"]["README.md"].decode() and "PreferenceFlow" not in final


def test_card_rendering_with_real_values(base_dir):
    from lerobot_prefflow.guidance_config import GuidanceConfig
    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

    config = PrefflowConfig(base_path="lerobot/pi05_base", base_revision="a" * 40, base_fingerprint="sha256:" + "b" * 64,
                            scored_steps=8, guidance=GuidanceConfig(weight=2.5), lambda_cap=0.5, lambda_zero=0.2,
                            grad_cap=3.0, device="cpu", tags=["franka"])
    metrics = {"pair_accuracy": 0.875, "score_margin": 1.25, "grad_norm_pairs": 0.42, "frac_above_cap": 0.125,
               "grad_norm_anchors": 0.031, "grad_norm_anchors_noisy": 0.05, "n_pairs": 64, "n_anchors": 32,
               "dataset_repo_id": "alice/pairs", "split": "2 held-out episodes (eval_split=0.1)"}
    results = {"description": "Simulated insertion, 50 episodes per task.", "rows": [
        {"method": "base", "usb": 0.62}, {"method": "prefflow λ=2.5", "usb": 0.9}]}
    card = render_model_card(config, repo_id="alice/scorer", dataset_repo_id="alice/pairs", metrics=metrics,
                                 results=results, scorer_file=base_dir / "model.safetensors", base_type="pi05")
    text = str(card)
    assert card.data.base_model == "lerobot/pi05_base"
    assert card.data.datasets == ["alice/pairs"]
    assert card.data.library_name == "lerobot" and "franka" in card.data.tags and "preferenceflow" in card.data.tags
    assert "[`lerobot/pi05_base`](https://huggingface.co/lerobot/pi05_base)" in text
    assert "[`alice/pairs`](https://huggingface.co/datasets/alice/pairs)" in text
    assert f"| base revision | `{'a' * 40}` |" in text and "sha256:" + "b" * 64 in text
    assert "| scored steps K | 8 |" in text and "| guidance weight λ (inference default) | 2.5 |" in text
    assert "| λ_cap (gradient-cap loss weight) | 0.5 |" in text and "| gradient cap g_max | 3.0 |" in text
    assert "| pair accuracy (F(a^H) > F(a^R)) | 0.875 |" in text
    assert "| mean ‖∇ₐF‖ on pairs | 0.4200 |" in text and "| mean ‖∇ₐF‖ on anchors (at a^E) | 0.0310 |" in text
    assert "Computed on 64 pairs and 32 anchors of `alice/pairs` (2 held-out episodes" in text
    assert "| method | usb | " in text and "| prefflow λ=2.5 | 0.9 | " in text
    assert "Simulated insertion, 50 episodes per task." in text
    assert "@article{tang2026preferenceflow" in text
    assert "--policy.guidance.weight=2.5" in text

    flat = render_model_card(config, results={"success_rate": 0.905})
    assert "| success_rate | 0.905 |" in str(flat) and "Not computed for this upload." in str(flat)
    local = render_model_card(PrefflowConfig(base_path="/data/base", base_fingerprint="sha256:c", device="cpu"),
                                  dataset_repo_id="local/pairs")
    assert local.data.base_model is None and local.data.datasets is None
    assert "you must provide it" in str(local)


def test_validation_metrics_match_training_objective(trained, pairs_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

    _, out = trained
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = PrefflowPolicy.from_pretrained(ckpt)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    dataset = LeRobotDataset(PAIRS_REPO, root=pairs_dir, return_uint8=True)
    metrics = policy.validation_metrics(pre, dataset, max_frames=None, batch_size=32)
    assert (metrics["n_pairs"], metrics["n_anchors"], metrics["n_frames"]) == (16, 16, 32)

    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=32))))
    _, logs = policy.forward(batch)  # the training objective's own diagnostics on the same frames
    assert metrics["pair_accuracy"] == pytest.approx(logs["pair_accuracy"])
    assert metrics["score_margin"] == pytest.approx(logs["score_margin"], abs=1e-5)
    assert metrics["grad_norm_pairs"] == pytest.approx(logs["grad_norm_pairs"], rel=1e-4)
    assert 0 < metrics["grad_norm_anchors"] and 0 < metrics["grad_norm_anchors_noisy"]
    sub = policy.validation_metrics(pre, dataset, max_frames=8)
    assert sub["n_frames"] == 8 and sub["n_pairs"] + sub["n_anchors"] == 8


def _eval_style_load(repo_id: str, revision: str | None, pairs_dir, overrides=()):
    """What lerobot-eval 0.6.1 does with `--policy.path=<repo>`: config from the Hub id, make_policy, processors."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(repo_id, cli_overrides=list(overrides))
    cfg.pretrained_path = Path(repo_id)
    cfg.pretrained_revision = revision
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata(PAIRS_REPO, root=pairs_dir))
    pre, post = make_pre_post_processors(cfg, pretrained_path=cfg.pretrained_path,
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, pre, post


@contextlib.contextmanager
def no_pickle():
    """A tripwire (not a replacement): any unpickling while loading from the Hub cache fails the test."""
    def refuse(*args, **kwargs):
        raise AssertionError("a pickle was loaded")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "load", refuse)
        mp.setattr(pickle, "load", refuse)
        mp.setattr(pickle, "loads", refuse)
        yield


def test_round_trip_through_hub_cache_with_revisions(trained, base_dir, other_base_dir, pairs_dir, offline_cache,
                                                     monkeypatch, tmp_path):
    _, out = trained
    # The base on the "Hub" too, and the scorer re-published against it (what `prefflow-push --base_path` does).
    base_commit = "1" * 40
    write_hub_cache(offline_cache, "alice/base", folder_files(base_dir), base_commit, ("main",))
    staged = tmp_path / "staged"
    stage_checkpoint(out, staged, repo_id="alice/scorer", base_path="alice/base", compute_metrics=False)
    main_files = folder_files(staged)
    pushed_config = json.loads(main_files["config.json"])
    assert pushed_config["base_path"] == "alice/base" and pushed_config["base_revision"] == base_commit  # pinned
    assert "[`alice/base`](https://huggingface.co/alice/base)" in main_files["README.md"].decode()
    # A second revision "v2" whose scorer weights differ; a pickle lies in the snapshot and must never be read.
    state = load_file(str(staged / "model.safetensors"))
    v2_weights = tmp_path / "v2.safetensors"
    save_file({k: v * 2 for k, v in state.items()}, str(v2_weights))
    v2_files = {**main_files, "model.safetensors": v2_weights.read_bytes(), "evil.pkl": pickle.dumps({"x": 1})}
    write_hub_cache(offline_cache, "alice/scorer", main_files, "a" * 40, ("main",))
    write_hub_cache(offline_cache, "alice/scorer", v2_files, "b" * 40, ("v2",))
    with no_pickle():
        policy, pre, post = _eval_style_load("alice/scorer", None, pairs_dir)
        v2_policy, _, _ = _eval_style_load("alice/scorer", "v2", pairs_dir)
    assert str(policy.config.base_path) == "alice/base" and policy.config.base_revision == base_commit
    assert torch.equal(policy.scorer.state_dict()[next(iter(policy.scorer.state_dict()))],
                       state[f"scorer.{next(iter(policy.scorer.state_dict()))}"])
    for key, value in v2_policy.scorer.state_dict().items():
        assert torch.equal(value, state[f"scorer.{key}"] * 2)  # weights at the asked revision

    # The loaded scorer acts exactly like the one that was trained.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy

    original = PrefflowPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    frame = LeRobotDataset(PAIRS_REPO, root=pairs_dir, return_uint8=True)[0]
    batch = pre({k: (v.unsqueeze(0) if isinstance(v, torch.Tensor) else [v]) for k, v in frame.items()})
    noise = torch.randn(1, original.backbone.chunk_size, original.backbone.padded_action_dim,
                        generator=torch.Generator().manual_seed(0))
    assert torch.allclose(policy.predict_action_chunk(batch, noise=noise),
                          original.predict_action_chunk(batch, noise=noise), atol=1e-6)

    # load_scorer honours revision for the scorer and for the base, and a local base override.
    with no_pickle():
        loaded, _, _ = load_scorer("alice/scorer", revision="v2", base_revision=base_commit)
    assert torch.equal(next(iter(loaded.scorer.state_dict().values())), next(iter(v2_policy.scorer.state_dict().values())))
    local, _, _ = load_scorer("alice/scorer", base_path=str(base_dir))
    assert Path(local.config.base_path) == base_dir
    with pytest.raises(BaseResolutionError, match="trained on a base with weights|fingerprint mismatch") as err:
        load_scorer("alice/scorer", base_path=str(other_base_dir))
    assert "The scorer `alice/scorer` needs the base `alice/base`" in str(err.value) and pushed_config["base_fingerprint"] in str(err.value)
    with pytest.raises(BaseResolutionError, match="not in the local Hub cache|Could not resolve base"):
        load_scorer("alice/scorer", base_revision="2" * 40)
    with pytest.raises(FileNotFoundError, match="hf download alice/scorer --revision v3"):
        load_scorer("alice/scorer", revision="v3")


def test_unresolvable_recorded_base_says_what_it_needs(trained, offline_cache, pairs_dir):
    recorder, _ = trained
    files = dict(recorder.repos["alice/scorer"])
    config = json.loads(files["config.json"])
    config["base_path"] = "/nowhere/pi05_base/pretrained_model"  # a path from the trainer's machine
    files["config.json"] = json.dumps(config).encode()
    write_hub_cache(offline_cache, "bob/scorer", files, "c" * 40, ("main",))
    with pytest.raises(BaseResolutionError) as err:
        _eval_style_load("bob/scorer", None, pairs_dir)
    message = str(err.value)
    assert "does not exist on this machine" in message and "/nowhere/pi05_base/pretrained_model" in message
    assert "The scorer `bob/scorer` needs the base" in message and config["base_fingerprint"] in message
    assert "--policy.base_path=" in message


def test_eval_style_base_override(trained, base_dir, offline_cache, pairs_dir):
    recorder, _ = trained
    files = dict(recorder.repos["alice/scorer"])
    config = json.loads(files["config.json"])
    config["base_path"] = "/nowhere/base"
    files["config.json"] = json.dumps(config).encode()
    write_hub_cache(offline_cache, "carol/scorer", files, "d" * 40, ("main",))
    policy, _, _ = _eval_style_load("carol/scorer", None, pairs_dir, overrides=[f"--base_path={base_dir}"])
    assert Path(policy.config.base_path) == base_dir and policy.config.base_fingerprint == config["base_fingerprint"]


def test_prefflow_push_publishes_checkpoint(trained, monkeypatch, tmp_path, capsys):
    _, out = trained
    recorder = HubRecorder().install(monkeypatch)
    monkeypatch.setenv("HF_TOKEN", "hf_test_token")
    results = tmp_path / "bench.json"
    results.write_text(json.dumps({"description": "sim bench", "rows": [{"method": "prefflow", "success": 0.75}]}))
    prefflow_push.main([str(out / "checkpoints" / "last"), "--repo_id=alice/scorer2", f"--results={results}",
              "--max_frames=8", "--branch=v1"])
    assert len(recorder.commits) == 1
    commit = recorder.commits[0]
    assert commit["repo_id"] == "alice/scorer2" and commit["revision"] == "v1"
    assert {"repo_id": "alice/scorer2", "branch": "v1"} in recorder.created
    assert set(commit["files"]) == EXPECTED_FILES
    card = commit["files"]["README.md"].decode()
    assert "| prefflow | 0.75 | " in card and "Computed on " in card and "# alice/scorer2" in card
    assert "Scorer pushed: https://huggingface.co/alice/scorer2" in capsys.readouterr().out


def test_push_errors(trained, base_dir, monkeypatch, tmp_path, capsys):
    _, out = trained
    recorder = HubRecorder().install(monkeypatch)
    with pytest.raises(PushError, match="--repo_id=<user>/<scorer>"):
        publish_checkpoint(out, None)
    with pytest.raises(SystemExit):
        prefflow_push.main([str(out), "--no_metrics"])
    assert "No Hub repo id" in capsys.readouterr().err
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setattr(constants, "HF_TOKEN_PATH", str(tmp_path / "no_token"))
    monkeypatch.setattr(constants, "HF_STORED_TOKENS_PATH", str(tmp_path / "no_tokens"))
    with pytest.raises(PushError, match="hf auth login"):
        publish_checkpoint(out, "alice/scorer", compute_metrics=False)
    monkeypatch.setenv("HF_TOKEN", "hf_test_token")
    with pytest.raises(PushError, match="not a prefflow scorer|outside the scorer"):
        publish_checkpoint(base_dir, "alice/base_as_scorer", compute_metrics=False)
    assert recorder.commits == []  # nothing was sent for any bad input
