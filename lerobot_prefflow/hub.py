"""Sharing `prefflow` scorers on the Hugging Face Hub.

A scorer repo holds the scorer only: `model.safetensors` (the scorer's tensors, a few MB), `config.json` (with the
base reference and the base weights' fingerprint), the processors (`policy_*processor*.json` + their step
safetensors), `train_config.json` and our model card `README.md`. The base policy is never uploaded; loading
resolves it from the recorded reference (`base_path` + `base_revision`, overridable at load time) and checks it
against `base_fingerprint`.

LeRobot 0.6.1's end of training (`lerobot_train.py`, after "End of training") calls
`policy.push_model_to_hub(cfg, state_dict=..., dataset_meta=...)` (one commit: weights, config, README from
`policy.generate_model_card`, train config), then `preprocessor.push_to_hub(repo_id)` and
`postprocessor.push_to_hub(repo_id)` (one commit each, no README). `PrefflowHubMixin` overrides the first two so the
README in the repo is ours and the upload is checked to be scorer-only; the processor commits do not touch it.

Loading (`PreTrainedPolicy.from_pretrained`, which lerobot-eval calls through `make_policy`) is overridden to
download only `*.json` and `*.safetensors` from the scorer repo, at the requested revision, before LeRobot reads it.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import os
import shutil
import sys
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

import torch

from .base import (
    BASE_WEIGHTS,
    BaseResolutionError,
    describe_base,
    fingerprint_weights,
    hub_offline,
    local_copy_hint,
    looks_like_hub_id,
    resolve_base,
)

logger = logging.getLogger(__name__)

# What may be read from, or uploaded to, a scorer repo. No pickle, ever.
SCORER_READ_PATTERNS = ["*.json", "*.safetensors"]
UPLOAD_PATTERNS = ["*.json", "*.safetensors", "README.md"]
MODEL_CARD_TEMPLATE = "scorer_model_card.md"
# A scorer's tensors all live under `scorer.`; anything else (or a huge file) means base weights leaked in.
SCORER_PREFIX = "scorer."
MAX_SCORER_BYTES = 512 * 1024**2
# Fields fixed by the trained weights: at load time they always come from the repo's own config.json.
TRAINED_FIELDS = ("base_fingerprint", "scored_steps", "scorer_width", "scorer_heads", "scorer_layers",
                  "feature_source", "temporal_self_attention")
DEFAULT_METRIC_FRAMES = 512


class PushError(RuntimeError):
    """A scorer cannot be published (no repo id, no credentials, not scorer-only, Hub refused)."""


# ---------------------------------------------------------------------------------------------------------------
# Model card
# ---------------------------------------------------------------------------------------------------------------
def hub_url(repo_id: str | None, repo_type: str = "model") -> str | None:
    if not repo_id or not looks_like_hub_id(repo_id) or "/" not in str(repo_id) or str(repo_id).startswith("local/"):
        return None  # `local/...` is LeRobot's convention for a dataset that only exists on disk
    from huggingface_hub import constants

    prefix = "" if repo_type == "model" else f"{repo_type}s/"
    return f"{constants.ENDPOINT.rstrip('/')}/{prefix}{repo_id}"


def card_template_path(name: str = MODEL_CARD_TEMPLATE) -> Path:
    """`hub_cards/<name>` of the source tree (override the folder with `PREFFLOW_HUB_CARDS`)."""
    folder = Path(os.environ.get("PREFFLOW_HUB_CARDS", Path(__file__).resolve().parents[1] / "hub_cards"))
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f"Model card template {path} not found (set PREFFLOW_HUB_CARDS to the hub_cards/ "
                                "folder of lerobot-prefflow).")
    return path


def normalise_results(results: Any) -> dict | None:
    """Benchmark results for the card: {"description", "columns", "rows"}, a list of row dicts, or a flat
    {metric: value} dict (shown as a two-column table)."""
    if results is None:
        return None
    if isinstance(results, (str, Path)):
        results = json.loads(Path(results).read_text())
    if isinstance(results, list):
        results = {"rows": results}
    if not isinstance(results, dict):
        raise ValueError("results must be a JSON object or a list of row objects.")
    if "rows" not in results:
        flat = {k: v for k, v in results.items() if k != "description"}
        results = {"description": results.get("description"),
                   "columns": ["metric", "value"],
                   "rows": [{"metric": k, "value": v} for k, v in flat.items()]}
    rows = [dict(r) for r in results["rows"]]
    columns = results.get("columns") or list(dict.fromkeys(k for r in rows for k in r))
    for row in rows:
        for key, value in row.items():
            if isinstance(value, float):
                row[key] = f"{value:.4g}"
    return {"description": results.get("description"), "columns": columns, "rows": rows}


def render_model_card(
    config,
    *,
    repo_id: str | None = None,
    dataset_repo_id: str | None = None,
    dataset: dict | None = None,
    training: dict | None = None,
    metrics: dict | None = None,
    results: Any = None,
    scorer_file: str | Path | None = None,
    base_type: str | None = None,
):
    """Our model card (a `huggingface_hub.ModelCard`) from `hub_cards/scorer_model_card.md`."""
    from huggingface_hub import ModelCard, ModelCardData

    base_reference = config.base_path
    base_model = base_reference if hub_url(base_reference) else None
    dataset_url = hub_url(dataset_repo_id, "dataset")
    card_data = ModelCardData(
        license=getattr(config, "license", None) or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted({"robotics", "lerobot", "prefflow", "preferenceflow", "test-time-guidance"}
                    | set(getattr(config, "tags", None) or [])),
        model_name="prefflow",
        datasets=[dataset_repo_id] if dataset_url else None,
        base_model=base_model,
        base_model_relation="adapter" if base_model else None,
    )
    scorer_size = scorer_params = "?"
    if scorer_file is not None and Path(scorer_file).is_file():
        from safetensors import safe_open

        size = Path(scorer_file).stat().st_size
        scorer_size = f"{size / 1024**2:.1f} MB" if size >= 1024**2 else f"{size / 1024:.0f} kB"
        with safe_open(str(scorer_file), framework="pt") as fh:
            scorer_params = f"{sum(math.prod(fh.get_slice(k).get_shape()) for k in fh.keys()):,}"
    return ModelCard.from_template(
        card_data,
        template_str=card_template_path().read_text(encoding="utf-8"),
        repo_id=repo_id,
        config=config,
        base_reference=base_reference,
        base_revision=config.base_revision,
        base_fingerprint=config.base_fingerprint,
        base_url=hub_url(base_model),
        base_type=base_type,
        dataset_repo_id=dataset_repo_id,
        dataset_url=dataset_url,
        dataset=dataset,
        training=training,
        metrics=metrics,
        results=normalise_results(results),
        scorer_size=scorer_size,
        scorer_params=scorer_params,
    )


def _training_context(cfg) -> dict | None:
    if cfg is None:
        return None
    from lerobot import __version__

    optimizer = getattr(cfg, "optimizer", None)
    return {"steps": cfg.steps, "batch_size": cfg.batch_size, "seed": cfg.seed,
            "lr": getattr(optimizer, "lr", None), "lerobot_version": __version__}


def _dataset_context(dataset_meta) -> dict | None:
    if dataset_meta is None:
        return None
    return {"episodes": dataset_meta.total_episodes, "frames": dataset_meta.total_frames, "fps": dataset_meta.fps}


# ---------------------------------------------------------------------------------------------------------------
# Validation metrics
# ---------------------------------------------------------------------------------------------------------------
def validation_metrics(policy, preprocessor, dataset, *, max_frames: int | None = DEFAULT_METRIC_FRAMES,
                       batch_size: int = 16, anchor_noise_seed: int = 0) -> dict:
    """Pair accuracy and ‖∇ₐF‖ on pairs and anchors of a pairs dataset, with the trained policy.

    True labels (no label flipping), gradients in the base's normalised action coordinates, as in training.
    `max_frames` frames are taken evenly spread over the dataset (all of them when None). Returns plain floats:
    pair_accuracy, score_margin, grad_norm_pairs (over both chunks of each pair), grad_norm_pairs_max,
    frac_above_cap, grad_norm_anchors (at a^E), grad_norm_anchors_noisy (at a^E + ε, ε ~ N(0, σ_a²)), n_pairs,
    n_anchors, n_frames.
    """
    from .data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE, ROLE_ANCHOR, ROLE_PAIR
    from .losses import gradient_norm, noisy_anchor_actions
    from .scorer import score_and_gradient

    n = len(dataset)
    indices = list(range(n))
    if max_frames is not None and n > max_frames:
        indices = sorted({round(i * (n - 1) / (max_frames - 1)) for i in range(max_frames)})
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, indices), batch_size=batch_size,
                                         shuffle=False, num_workers=0)
    k, cap = policy.config.scored_steps, policy.config.grad_cap
    generator = torch.Generator().manual_seed(anchor_noise_seed)
    correct = margin = pair_norm = above = 0.0
    pair_max = 0.0
    anchor_norm = anchor_noisy = 0.0
    n_pairs = n_anchors = 0
    was_training = policy.training
    policy.eval()
    try:
        for raw in loader:
            batch = preprocessor(raw)
            with torch.no_grad():
                encoded = policy.backbone.encode(batch)
                context = policy.scorer.project_context(encoded.tokens)
            role = batch[ROLE].reshape(-1)
            human, robot = batch[HUMAN_CHUNK][:, :k].float(), batch[ROBOT_CHUNK][:, :k].float()
            pairs, anchors = role == ROLE_PAIR, role == ROLE_ANCHOR
            with torch.enable_grad(), torch.inference_mode(False):
                if pairs.any():
                    ctx, mask = context[pairs], encoded.mask[pairs]
                    scores, grads = score_and_gradient(policy.scorer, torch.cat([ctx, ctx]), torch.cat([mask, mask]),
                                                       torch.cat([human[pairs], robot[pairs]]), create_graph=False)
                    s_h, s_r = scores.detach().chunk(2)
                    norms = gradient_norm(grads.detach())
                    correct += float((s_h > s_r).sum())
                    margin += float((s_h - s_r).sum())
                    pair_norm += float(norms.sum())
                    above += float((norms > cap).sum())
                    pair_max = max(pair_max, float(norms.max()))
                    n_pairs += int(pairs.sum())
                if anchors.any():
                    ctx, mask, a_e = context[anchors], encoded.mask[anchors], human[anchors]
                    _, g = score_and_gradient(policy.scorer, ctx, mask, a_e, create_graph=False)
                    anchor_norm += float(gradient_norm(g.detach()).sum())
                    noisy = noisy_anchor_actions(a_e.cpu(), policy.config.anchor_noise_std, generator).to(a_e.device)
                    _, g = score_and_gradient(policy.scorer, ctx, mask, noisy, create_graph=False)
                    anchor_noisy += float(gradient_norm(g.detach()).sum())
                    n_anchors += int(anchors.sum())
    finally:
        policy.train(was_training)

    def ratio(value, count):
        return value / count if count else None

    return {
        "pair_accuracy": ratio(correct, n_pairs),
        "score_margin": ratio(margin, n_pairs),
        "grad_norm_pairs": ratio(pair_norm, 2 * n_pairs),
        "grad_norm_pairs_max": pair_max if n_pairs else None,
        "frac_above_cap": ratio(above, 2 * n_pairs),
        "grad_norm_anchors": ratio(anchor_norm, n_anchors),
        "grad_norm_anchors_noisy": ratio(anchor_noisy, n_anchors),
        "n_pairs": n_pairs,
        "n_anchors": n_anchors,
        "n_frames": len(indices),
    }


def metrics_dataset(repo_id: str, root: str | None = None, episodes: list[int] | None = None,
                    revision: str | None = None, eval_split: float = 0.0):
    """The pairs dataset to compute card metrics on, and a label for it.

    With `eval_split` > 0 these are the episodes lerobot-train held out (its rule: the last ceil(n · split)
    episodes of each task); otherwise the given episodes (or all), which the scorer may have been trained on.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    kwargs = {"root": root, "revision": revision, "return_uint8": True}
    split = "all episodes (training data)" if episodes is None else f"episodes {episodes}"
    if eval_split and eval_split > 0:
        full = LeRobotDataset(repo_id, episodes=episodes, **kwargs)
        base_episodes = full.episodes if full.episodes is not None else list(range(full.num_episodes))
        tasks = full.meta.episodes["tasks"]
        by_task: dict[str, list[int]] = {}
        for ep in base_episodes:
            by_task.setdefault(tasks[ep][0] if tasks[ep] else "", []).append(ep)
        episodes = [ep for eps in by_task.values() for ep in eps[len(eps) - math.ceil(len(eps) * eval_split):]]
        split = f"{len(episodes)} held-out episodes (eval_split={eval_split})"
    return LeRobotDataset(repo_id, episodes=episodes, **kwargs), split


def _metrics_frames() -> int:
    return int(os.environ.get("PREFFLOW_CARD_METRIC_FRAMES", DEFAULT_METRIC_FRAMES))


def _compute_card_metrics(policy, preprocessor, repo_id, root=None, episodes=None, revision=None,
                          eval_split=0.0, max_frames=None) -> dict | None:
    """Best effort: a push never fails because metrics could not be computed (the card then says so)."""
    max_frames = _metrics_frames() if max_frames is None else max_frames
    if max_frames <= 0 or not repo_id:
        return None
    try:
        dataset, split = metrics_dataset(repo_id, root, episodes, revision, eval_split)
        metrics = validation_metrics(policy, preprocessor, dataset, max_frames=max_frames)
    except Exception as err:  # noqa: BLE001
        logger.warning("prefflow: validation metrics for the model card failed (%s: %s); the card will omit them.",
                       type(err).__name__, err)
        return None
    metrics.update(dataset_repo_id=repo_id, split=split)
    logger.info("prefflow: card metrics on %s: %s", split, metrics)
    return metrics


# ---------------------------------------------------------------------------------------------------------------
# Upload
# ---------------------------------------------------------------------------------------------------------------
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
    with safe_open(str(weights), framework="pt") as fh:
        foreign = [k for k in fh.keys() if not k.startswith(SCORER_PREFIX)]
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


# ---------------------------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------------------------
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


def _adopt_trained_fields(config, recorded: dict, source: str) -> None:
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
            dataset=_dataset_context(dataset_meta), training=_training_context(cfg), metrics=metrics,
            results=results if results is not None else os.environ.get("PREFFLOW_CARD_RESULTS") or None,
            scorer_file=scorer_file, base_type=getattr(getattr(base, "config", None), "type", None),
        )

    def _stage_and_upload(self, repo_id: str, *, token=None, private=None, branch=None, create_pr=None,
                          commit_message=None, state_dict=None, cfg=None, dataset_meta=None, metrics=None,
                          dataset_repo_id=None):
        with TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
            staged = Path(tmp) / "scorer"
            if state_dict is not None:
                self.save_pretrained(staged, state_dict=state_dict)
            else:
                self.save_pretrained(staged)
            if cfg is not None:
                cfg.save_pretrained(staged)  # train_config.json, as LeRobot uploads it
            pinned = finalize_staged(staged)
            config = self.config
            card_config = copy.copy(config)  # the card shows the pinned base revision that was uploaded
            card_config.base_revision = pinned.get("base_revision")
            original, self.config = self.config, card_config
            try:
                card = self.generate_model_card(dataset_repo_id, self.name, config.license, config.tags, cfg=cfg,
                                                dataset_meta=dataset_meta, metrics=metrics,
                                                scorer_file=staged / BASE_WEIGHTS, repo_id=repo_id)
            finally:
                self.config = original
            card.save(str(staged / "README.md"))
            commit = upload_scorer_folder(staged, repo_id, token=token, private=private, branch=branch,
                                          create_pr=create_pr, commit_message=commit_message)
        logger.info("prefflow: scorer pushed to %s", getattr(getattr(commit, "repo_url", None), "url", repo_id))
        return commit

    # -- lerobot-train's end-of-training upload ---------------------------------------------------------------------
    def push_model_to_hub(self, cfg, peft_model=None, state_dict=None, dataset_meta=None):
        """Replaces `PreTrainedPolicy.push_model_to_hub` (called by lerobot-train 0.6.1 at the end of training,
        before it pushes the processors): scorer files + train config + our card, one commit."""
        if peft_model is not None:
            raise PushError("prefflow does not support PEFT (`--policy.use_peft`): only the small scorer is trained.")
        repo_id = require_repo_id(self.config.repo_id)
        token = require_token()
        metrics = None
        if cfg is not None and getattr(cfg, "dataset", None) is not None:
            from .policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

            try:
                preprocessor, _ = make_prefflow_pre_post_processors(self.config)
            except Exception as err:  # noqa: BLE001
                logger.warning("prefflow: could not rebuild the preprocessor for card metrics: %s", err)
            else:
                metrics = _compute_card_metrics(self, preprocessor, cfg.dataset.repo_id, cfg.dataset.root,
                                                cfg.dataset.episodes, cfg.dataset.revision,
                                                getattr(cfg.dataset, "eval_split", 0.0))
        return self._stage_and_upload(
            repo_id, token=token, private=self.config.private, state_dict=state_dict, cfg=cfg,
            dataset_meta=dataset_meta, metrics=metrics,
            dataset_repo_id=getattr(getattr(cfg, "dataset", None), "repo_id", None),
            commit_message="Upload PreferenceFlow scorer, train config and model card",
        )

    # -- policy.push_to_hub(...) / save_pretrained(push_to_hub=True) ----------------------------------------------
    def push_to_hub(self, repo_id: str, *, commit_message: str | None = None, private: bool | None = None,
                    token: str | None = None, branch: str | None = None, create_pr: bool | None = None,
                    allow_patterns=None, ignore_patterns=None, delete_patterns=None, card_kwargs: dict | None = None):
        """Scorer-only upload with our card (no processors: push them with `preprocessor.push_to_hub(repo_id)`
        or publish a whole checkpoint with `prefflow-push`)."""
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
        folder = Path(source) if Path(source).is_dir() else download_scorer(source, revision, **hub_kwargs)
        recorded = json.loads((folder / "config.json").read_text()) if (folder / "config.json").is_file() else {}
        if config is not None:
            _adopt_trained_fields(config, recorded, source)
        try:
            return super().from_pretrained(folder, config=config, **kwargs)
        except BaseResolutionError as err:
            used = getattr(config, "base_path", None) if config is not None else recorded.get("base_path")
            raise BaseResolutionError(f"{err}\n{base_needed_message(label, revision, recorded, used)}") from err


def load_scorer(repo_id_or_path: str | Path, *, revision: str | None = None, base_path: str | None = None,
                base_revision: str | None = None, device: str | None = None, **config_overrides):
    """(policy, preprocessor, postprocessor) of a scorer, everything at `revision` (config, weights, processors),
    its base from the recorded reference or `base_path`/`base_revision`."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from .policies.prefflow.modeling_prefflow import PrefflowPolicy

    source = str(repo_id_or_path)
    folder = Path(source) if Path(source).is_dir() else download_scorer(source, revision)
    config = PreTrainedConfig.from_pretrained(folder)
    if base_path is not None:
        config.base_path, config.base_revision = str(base_path), base_revision
    elif base_revision is not None:
        config.base_revision = base_revision
    if device is not None:
        config.device = device
    for key, value in config_overrides.items():
        setattr(config, key, value)
    config.pretrained_path = folder
    policy = PrefflowPolicy.from_pretrained(folder, config=config, hub_source=source,
                                            **({"revision": revision} if revision else {}))
    pre, post = make_pre_post_processors(config, pretrained_path=str(folder),
                                         preprocessor_overrides={"device_processor": {"device": str(config.device)}})
    return policy, pre, post


# ---------------------------------------------------------------------------------------------------------------
# prefflow-push
# ---------------------------------------------------------------------------------------------------------------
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
    from lerobot.configs.policies import PreTrainedConfig

    source = find_pretrained_model(checkpoint)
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
            from .base import fingerprint_mismatch_message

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
        from lerobot.policies.factory import make_pre_post_processors

        from .policies.prefflow.modeling_prefflow import PrefflowPolicy

        policy = PrefflowPolicy.from_pretrained(staged, config=config)
        base_type = policy.base.config.type
        pre, _ = make_pre_post_processors(config, pretrained_path=str(staged))
        eval_split = 0.0 if pairs_episodes is not None else float(dataset_cfg.get("eval_split") or 0.0)
        metrics = _compute_card_metrics(policy, pre, dataset_repo_id, dataset_root,
                                        pairs_episodes if pairs_episodes is not None else dataset_cfg.get("episodes"),
                                        None if pairs_repo_id else dataset_cfg.get("revision"), eval_split,
                                        max_frames=max_frames)
    dataset = None
    if dataset_repo_id:
        try:
            from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

            dataset = _dataset_context(LeRobotDatasetMetadata(dataset_repo_id, root=dataset_root))
        except Exception:  # noqa: BLE001  (the card just omits the sizes)
            dataset = None
    training = None
    if train_cfg:
        from lerobot import __version__

        training = {"steps": train_cfg.get("steps"), "batch_size": train_cfg.get("batch_size"),
                    "seed": train_cfg.get("seed"), "lr": (train_cfg.get("optimizer") or {}).get("lr"),
                    "lerobot_version": __version__}
    card = render_model_card(config, repo_id=repo_id, dataset_repo_id=dataset_repo_id, dataset=dataset,
                             training=training, metrics=metrics, results=results,
                             scorer_file=staged / BASE_WEIGHTS, base_type=base_type)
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


def _parse_episodes(text: str | None) -> list[int] | None:
    if not text:
        return None
    return [int(x) for x in text.replace("[", "").replace("]", "").split(",") if x.strip()]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="prefflow-push",
        description="Publish a trained prefflow scorer checkpoint on the Hugging Face Hub (scorer only, no base "
                    "weights; our model card).")
    parser.add_argument("checkpoint", help="a lerobot-train output dir, checkpoints/<step> or pretrained_model")
    parser.add_argument("--repo_id", "--repo-id", dest="repo_id", help="<user or org>/<scorer name>")
    parser.add_argument("--private", action="store_true")
    parser.add_argument("--branch", default=None, help="push to this branch (created if needed)")
    parser.add_argument("--commit_message", default=None)
    parser.add_argument("--base_path", default=None,
                        help="publish this base reference instead of the recorded one (e.g. the Hub id of the base "
                             "you uploaded); it must have the scorer's base fingerprint")
    parser.add_argument("--base_revision", default=None)
    parser.add_argument("--results", default=None, help="benchmark results JSON to show on the card")
    parser.add_argument("--pairs_repo_id", default=None, help="pairs dataset for the card metrics (default: the "
                                                              "training dataset from train_config.json)")
    parser.add_argument("--pairs_root", default=None)
    parser.add_argument("--pairs_episodes", default=None, help="e.g. 8,9 (held-out episodes)")
    parser.add_argument("--max_frames", type=int, default=DEFAULT_METRIC_FRAMES)
    parser.add_argument("--no_metrics", action="store_true")
    parser.add_argument("--dry_run", default=None, metavar="DIR",
                        help="write what would be uploaded to DIR and print it; push nothing")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    stage_kwargs = dict(base_path=args.base_path, base_revision=args.base_revision, results=args.results,
                        compute_metrics=not args.no_metrics, pairs_repo_id=args.pairs_repo_id,
                        pairs_root=args.pairs_root, pairs_episodes=_parse_episodes(args.pairs_episodes),
                        max_frames=args.max_frames)
    try:
        if args.dry_run:
            repo_id = args.repo_id or "<user>/<scorer>"
            staged = Path(args.dry_run)
            stage_checkpoint(args.checkpoint, staged, repo_id=repo_id, **stage_kwargs)
            for name in scorer_file_set(staged):
                print(f"{(staged / name).stat().st_size:>12,d}  {name}")
            return
        commit = publish_checkpoint(args.checkpoint, args.repo_id, private=args.private or None, branch=args.branch,
                                    commit_message=args.commit_message, **stage_kwargs)
    except (PushError, BaseResolutionError, FileNotFoundError) as err:
        print(f"prefflow-push: {err}", file=sys.stderr)
        raise SystemExit(2) from err
    print(f"Scorer pushed: {getattr(getattr(commit, 'repo_url', None), 'url', args.repo_id)}")
