"""`prefflow-push`: publish a trained scorer checkpoint on the Hub (scorer only, our card); see docs/hub.md."""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

from ..atomic import partial_sibling, remove_stale_partials, replace_folder
from ..experiments.report import card_results, is_bench_results
from ..hub.card_metrics import DEFAULT_METRIC_FRAMES


def _parse_episodes(text: str | None) -> list[int] | None:
    if not text:
        return None
    return [int(x) for x in text.replace("[", "").replace("]", "").split(",") if x.strip()]


def _results(path: str | None):
    """`--results`: a prefflow-bench results.json becomes the card's small table (method, task, successes,
    interval); any other JSON is shown as it is (hub/card.py, normalise_results)."""
    if path is None:
        return None
    try:
        results = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise SystemExit(f"prefflow-push: --results {path}: {err}; give a JSON file, e.g. a prefflow-bench "
                         "results.json") from err
    return card_results(results) if is_bench_results(results) else results


def stage_dry_run(target: Path, stage) -> Path:
    """`--dry_run DIR`: stage into a hidden sibling of DIR and move it into place only when complete, so that a
    kill leaves DIR absent (or as an earlier dry run left it), never half written. An existing DIR is replaced only
    if it is empty or an earlier dry run's (a prefflow config.json); any other folder is refused, not deleted."""
    from ..hub.upload import PushError

    target = target.expanduser().absolute()
    if target.exists():
        try:
            is_earlier = json.loads((target / "config.json").read_text()).get("type") == "prefflow"
        except (OSError, ValueError, AttributeError):
            is_earlier = False
        if not target.is_dir() or (any(target.iterdir()) and not is_earlier):
            raise PushError(f"--dry_run {target} exists and is not an earlier dry run's folder; give a new or empty "
                            "folder (its contents would be replaced).")
    remove_stale_partials(target)  # left by a dry run that was killed
    tmp = partial_sibling(target)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        stage(tmp)
        return replace_folder(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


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
    from ..base import BaseResolutionError
    from ..hub.upload import PushError, scorer_file_set
    from ..policies.prefflow.publishing import publish_checkpoint, stage_checkpoint

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    stage_kwargs = dict(base_path=args.base_path, base_revision=args.base_revision, results=_results(args.results),
                        compute_metrics=not args.no_metrics, pairs_repo_id=args.pairs_repo_id,
                        pairs_root=args.pairs_root, pairs_episodes=_parse_episodes(args.pairs_episodes),
                        max_frames=args.max_frames)
    try:
        if args.dry_run:
            repo_id = args.repo_id or "<user>/<scorer>"
            staged = stage_dry_run(Path(args.dry_run),
                                   lambda tmp: stage_checkpoint(args.checkpoint, tmp, repo_id=repo_id, **stage_kwargs))
            for name in scorer_file_set(staged):
                print(f"{(staged / name).stat().st_size:>12,d}  {name}")
            return
        commit = publish_checkpoint(args.checkpoint, args.repo_id, private=args.private or None, branch=args.branch,
                                    commit_message=args.commit_message, **stage_kwargs)
    except (PushError, BaseResolutionError, FileNotFoundError) as err:
        print(f"prefflow-push: {err}", file=sys.stderr)
        raise SystemExit(2) from err
    print(f"Scorer pushed: {getattr(getattr(commit, 'repo_url', None), 'url', args.repo_id)}")
