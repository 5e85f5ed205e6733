"""The scorer's model card, rendered from `hub_cards/scorer_model_card.md`."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from ..base import looks_like_hub_id
from ..package_data import hub_card_template

MODEL_CARD_TEMPLATE = "scorer_model_card.md"


def hub_url(repo_id: str | None, repo_type: str = "model") -> str | None:
    if not repo_id or not looks_like_hub_id(repo_id) or "/" not in str(repo_id) or str(repo_id).startswith("local/"):
        return None  # `local/...` is LeRobot's convention for a dataset that only exists on disk
    from huggingface_hub import constants

    prefix = "" if repo_type == "model" else f"{repo_type}s/"
    return f"{constants.ENDPOINT.rstrip('/')}/{prefix}{repo_id}"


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


def _fmt(value, spec: str = ".3f") -> str:
    return "n/a" if value is None else format(value, spec)


def tuning_context(tuning: Any) -> dict | None:
    """The card's view of a `tuning.json` (prefflow-tune, lerobot_prefflow/tuning/): the choice, the rule, one
    row per candidate and the safety view of the choice, formatted. A path, a dict or None."""
    if tuning is None:
        return None
    if isinstance(tuning, (str, Path)):
        tuning = json.loads(Path(tuning).read_text())
    holdout, choice, safety = tuning.get("holdout") or {}, tuning.get("choice") or {}, tuning.get("safety") or {}
    chosen = choice.get("guidance") or {}  # GuidanceConfig fields (tuning.json format 2)
    checks = tuning.get("checks") or {}
    rows = []
    for c in tuning.get("candidates") or []:
        rows.append({"label": c.get("label"), "gap_closed": _fmt(c.get("gap_closed_mean")),
                     "overshoot": _fmt(c.get("overshoot_mean")), "drift": _fmt(c.get("drift_mean")),
                     "anchor_move": _fmt(c.get("anchor_move_mean"), ".4g"),
                     "clip_share": _fmt((c.get("safety") or {}).get("clip_share")),
                     "feasible": "yes" if c.get("feasible") else "no: " + "; ".join(c.get("violations") or []),
                     "chosen": c.get("label") == choice.get("label")})
    dims = [{"dim": f"{d['dim']}" + (f" ({d['name']})" if d.get("name") else ""), "p50": _fmt(d.get("p50"), ".4g"),
             "p90": _fmt(d.get("p90"), ".4g"), "max": _fmt(d.get("max"), ".4g")} for d in safety.get("per_dim") or []]
    largest = safety.get("largest_move")
    pairs = tuning.get("heldout_pair_metrics") or {}
    clip = safety.get("clip_share")
    return {
        "choice": choice.get("label"), "weight": chosen.get("weight"), "schedule": chosen.get("schedule"),
        "rule": (tuning.get("rule") or {}).get("text"),
        "holdout_repo_id": holdout.get("repo_id"), "takeover_episodes": holdout.get("takeover_episodes"),
        "windows": holdout.get("windows_evaluated"), "anchors": holdout.get("anchors_evaluated"),
        "window_gap": _fmt(holdout.get("median_window_gap"), ".4g"),
        "pair_accuracy": _fmt(pairs.get("pair_accuracy")), "bt_loss": _fmt(pairs.get("bt_loss"), ".4f"),
        "n_pairs": pairs.get("n_pairs"), "rows": rows, "dims": dims,
        "clip_share": "n/a" if clip is None else f"{clip:.1%}", "capped": safety.get("capped", True),
        "max_norm": checks.get("max_norm"),
        "guided": bool(chosen.get("weight")),
        "overlap_checked": bool((checks.get("overlap") or {}).get("checked")),
        "largest": None if not largest else (f"{largest['value']:.4g} (dim {largest['dim']}, chunk step "
                                             f"{largest['chunk_step']}, {largest['role']} of episode "
                                             f"{largest['episode']} frame {largest['frame']})"),
    }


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
    tuning: Any = None,
):
    """Our model card (a `huggingface_hub.ModelCard`) from `hub_cards/scorer_model_card.md`; `tuning`: the
    checkpoint's `tuning.json` (path or dict), shown as held-out metrics, chosen settings and safety view."""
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
        template_str=hub_card_template(MODEL_CARD_TEMPLATE).read_text(encoding="utf-8"),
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
        tuning=tuning_context(tuning),
    )


def training_context(cfg) -> dict | None:
    """The card's training facts from lerobot-train's config: a `TrainPipelineConfig` or its `train_config.json`."""
    if not cfg:
        return None
    from lerobot import __version__

    get = cfg.get if isinstance(cfg, dict) else (lambda name: getattr(cfg, name, None))
    optimizer = get("optimizer") or {}
    lr = optimizer.get("lr") if isinstance(optimizer, dict) else getattr(optimizer, "lr", None)
    return {"steps": get("steps"), "batch_size": get("batch_size"), "seed": get("seed"), "lr": lr,
            "lerobot_version": __version__}


def dataset_context(dataset_meta) -> dict | None:
    if dataset_meta is None:
        return None
    return {"episodes": dataset_meta.total_episodes, "frames": dataset_meta.total_frames, "fps": dataset_meta.fps}
