"""The pairs dataset's card (`README.md`) and its upload to the Hub."""

from __future__ import annotations

import string
from pathlib import Path

from ..package_data import hub_card_template
from .pairs_config import PairsConfig
from .plan import Plan
from .sources import Source

CARD_TEMPLATE = "pairs_dataset_card.md"


def render_card(values: dict) -> str:
    """`hub_cards/pairs_dataset_card.md` with `$name` placeholders filled from `values`."""
    text = hub_card_template(CARD_TEMPLATE).read_text(encoding="utf-8")
    return string.Template(text).safe_substitute({k: str(v) for k, v in values.items()})


def card_values(cfg: PairsConfig, takeovers: Source, demos: Source | None, plan: Plan, base: dict, use_videos,
                total_episodes: int) -> dict:
    s = plan.stats
    return {
        "repo_id": cfg.output.repo_id, "license": cfg.output.license, "scored_steps": cfg.scored_steps,
        "stride": cfg.stride, "scored_offset": cfg.scored_offset, "joins_split": s.get("joins_split", 0),
        "seed": cfg.seed, "batch_size": cfg.policy.batch_size, "pairs": s["windows"], "anchors": s["anchors"],
        "episodes": total_episodes, "pair_episodes": s["episodes_with_pairs"],
        "anchor_episodes": s["demo_episodes_with_anchors"], "segments": s["segments"],
        "takeover_frames": s["takeover_frames"], "short_segments": s["segments_shorter_than_k"],
        "takeovers_repo_id": takeovers.repo_id, "takeovers_revision": takeovers.args.revision or "main",
        "takeovers_episodes": s["takeover_episodes"], "intervention_key": takeovers.flag_key,
        "demos_repo_id": demos.repo_id if demos else "(none)",
        "demos_revision": (demos.args.revision or "main") if demos else "-", "demos_stride": cfg.demos.stride,
        "demos_episodes": s["demo_episodes"], "base_path": base["path"], "base_revision": base["revision"] or "main",
        "base_type": base["type"], "base_fingerprint": base["fingerprint"], "fps": takeovers.fps,
        "cameras": ", ".join(f"`{c}`" for c in base["cameras"]), "action_dim": base["action_dim"],
        "storage": "video" if use_videos else "image",
    }


def push_dataset(root: Path, repo_id: str, private: bool, api=None) -> str:
    """Upload the finished dataset folder as a LeRobot v3 dataset repo (tagged with LeRobot's codebase version)."""
    from huggingface_hub import HfApi
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    api = api or HfApi()
    api.create_repo(repo_id=repo_id, repo_type="dataset", private=private, exist_ok=True)
    api.upload_folder(repo_id=repo_id, folder_path=str(root), repo_type="dataset", ignore_patterns=["images/"],
                      commit_message="prefflow-pairs: preference pairs dataset")
    api.create_tag(repo_id=repo_id, tag=CODEBASE_VERSION, repo_type="dataset", exist_ok=True)
    return f"https://huggingface.co/datasets/{repo_id}"
