"""`prefflow-tune`: choose λ and the guidance schedule from held-out takeovers, with no robot (lerobot_prefflow/tuning/).

    prefflow-pairs ... --output.root=data/pairs_x --holdout_fraction=0.2      # also writes data/pairs_x_holdout
    lerobot-train --policy.type=prefflow --dataset.root=data/pairs_x ...     # the scorer never sees the holdout
    prefflow-tune --policy.path=outputs/prefflow/checkpoints/last/pretrained_model \\
        --holdout.root=data/pairs_x_holdout --lambdas=0.5,1,2,4,8 --schedules=constant,last,posthoc --write

For every (λ, schedule) it samples guided chunks at the held-out windows' first observations and at the held-out
demo anchors, from the same noise per state as the base's own chunk (λ = 0), and measures how much of the
human − robot gap guidance closes, how far it overshoots or drifts, how far it moves the anchors, and a safety view
(|guided − base| per action dim, how often `guidance.max_norm` binds). It picks by the rule printed with the table
and, with `--write`, writes the choice into the checkpoint's config.json (lerobot-eval / lerobot-rollout then use
it with no flag) and everything into tuning.json beside it (shown on the model card by `prefflow-push`).

    prefflow-tune --rank_features --policy.path=<scorer A> --policy.path=<scorer B> --holdout.root=...

ranks scorers (e.g. trained with different `feature_source`) by held-out pair accuracy and Bradley–Terry loss.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from ..data.schema import pairs_offset
from ..data.split import read_pairs_meta, source_episodes

logger = logging.getLogger("prefflow-tune")


def _bool(text: str) -> bool:
    value = str(text).strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="prefflow-tune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy.path", dest="policy_paths", action="append", default=[], metavar="PATH",
                   help="trained scorer: a pretrained_model folder, a lerobot-train output dir or a Hub id "
                        "(repeat with --rank_features to compare several)")
    p.add_argument("--policy.base_path", dest="base_path", default=None,
                   help="load the base from here instead of the recorded reference (its fingerprint is checked)")
    p.add_argument("--policy.device", dest="device", default=None, help="cpu, cuda, … (default: the config's)")
    p.add_argument("--holdout.root", dest="holdout_root", default=None,
                   help="held-out pairs: `<output.root>_holdout` from prefflow-pairs --holdout_fraction")
    p.add_argument("--holdout.repo_id", dest="holdout_repo_id", default=None,
                   help="its repo id (default: the one recorded in its meta/prefflow_pairs.json)")
    p.add_argument("--lambdas", default="0.5,1,2,4,8", help="λ > 0 to try, comma-separated (λ = 0 always runs)")
    p.add_argument("--schedules", default=None,
                   help="comma-separated, from constant, ramp, last, last:N, custom, posthoc (default: the "
                        "checkpoint's own)")
    p.add_argument("--max_windows", type=int, default=256,
                   help="evaluate at most this many held-out windows and this many anchors (seeded choice)")
    p.add_argument("--seed", type=int, default=0, help="seeds the choice of rows and the anchors' noise")
    p.add_argument("--batch_size", type=int, default=16)
    p.add_argument("--max_overshoot", type=float, default=0.25, help="rule: bound on the mean overshoot")
    p.add_argument("--max_anchor_move", type=float, default=0.25,
                   help="rule: bound on the mean anchor move, as a fraction of the median window gap ‖h − r‖")
    p.add_argument("--tie_tolerance", type=float, default=0.01,
                   help="rule: gap-closed differences up to this are ties, won by the smaller λ")
    p.add_argument("--write", type=_bool, nargs="?", const=True, default=False,
                   help="write the choice into the checkpoint's config.json and tuning.json beside it")
    p.add_argument("--rank_features", type=_bool, nargs="?", const=True, default=False,
                   help="only rank the given scorers by held-out pair accuracy and Bradley–Terry loss")
    p.add_argument("--progress", type=_bool, nargs="?", const=True, default=True, help="tqdm bars (default: true)")
    p.add_argument("--save", default=None, metavar="JSON",
                   help="also write what was printed (the ranking, or the grid and its choice) to this JSON file")
    return p


def _scorer_folder(path: str) -> tuple[Path, bool]:
    """The scorer's local folder and whether it is the user's own (writable) checkpoint, not a Hub snapshot."""
    from ..hub.download import download_scorer
    from ..policies.prefflow.publishing import find_pretrained_model

    if Path(path).expanduser().exists():
        return find_pretrained_model(path), True
    return download_scorer(path), False


def _holdout(args, tuning):
    if not args.holdout_root:
        raise tuning.TuningError("Name the held-out pairs: `--holdout.root=<output.root>_holdout` (made by "
                                 "`prefflow-pairs ... --holdout_fraction=0.2`).")
    root = Path(args.holdout_root).expanduser()
    if not (root / "meta" / "info.json").is_file():
        raise tuning.TuningError(f"{root} is not a LeRobot dataset (no meta/info.json). Pass the held-out pairs "
                                 "that `prefflow-pairs --holdout_fraction=...` wrote to `<output.root>_holdout`.")
    meta = read_pairs_meta(root)
    if meta is None:
        raise tuning.TuningError(f"{root} has no meta/prefflow_pairs.json, so its base and episodes are unknown. "
                                 "Make held-out pairs with `prefflow-pairs ... --holdout_fraction=0.2` and pass "
                                 "`--holdout.root=<output.root>_holdout`.")
    split = meta.get("split") or {}
    repo_id = args.holdout_repo_id or (split.get("holdout_repo_id") if split.get("side") == "holdout" else None) \
        or (meta.get("plan") or {}).get("output_repo_id") or f"local/{root.name}"
    episodes = source_episodes(meta)
    info = {"root": str(root), "repo_id": repo_id, "side": split.get("side"), "takeovers":
            ((meta.get("plan") or {}).get("takeovers") or {}).get("repo_id"), **episodes}
    return root, meta, info


def _check_scorer(folder: Path, label: str, meta: dict, root: Path, tuning) -> dict:
    """Base and episode checks of one scorer against the held-out pairs, before anything is loaded."""
    config = json.loads((folder / "config.json").read_text())
    if config.get("type") != "prefflow":
        raise tuning.TuningError(f"{label} is a `{config.get('type')}` checkpoint, not a prefflow scorer; pass the "
                                 "pretrained_model folder lerobot-train saved for `--policy.type=prefflow`.")
    tuning.check_same_base(config, meta, label, root)
    converted_k = int((meta.get("plan") or {}).get("scored_steps") or config.get("scored_steps") or 0)
    if converted_k < int(config.get("scored_steps", 0)):
        raise tuning.TuningError(f"The held-out pairs {root} hold K={converted_k} steps but the scorer scores "
                                 f"K={config.get('scored_steps')}; convert them with `prefflow-pairs "
                                 f"--scored_steps={config.get('scored_steps')}`.")
    if pairs_offset(root) != int(config.get("scored_offset", 0)):
        raise tuning.TuningError(f"The held-out pairs {root} were converted with `--scored_offset={pairs_offset(root)}` "
                                 f"but the scorer has scored_offset={config.get('scored_offset', 0)}; convert them "
                                 f"with `prefflow-pairs --scored_offset={config.get('scored_offset', 0)}`.")
    return tuning.check_no_overlap(meta, root, folder)


def run(args) -> dict:
    from .. import tuning
    from ..base import BaseResolutionError

    if not args.policy_paths:
        raise tuning.TuningError("Name the trained scorer: `--policy.path=<pretrained_model folder or Hub id>`.")
    if len(args.policy_paths) > 1 and not args.rank_features:
        raise tuning.TuningError("Several `--policy.path`: λ is tuned for one scorer at a time. Pass one, or add "
                                 "`--rank_features` to compare the scorers on the held-out pairs.")
    if args.max_windows is not None and args.max_windows <= 0:
        raise tuning.TuningError(f"`--max_windows` must be > 0, got {args.max_windows}.")
    if args.batch_size <= 0:
        raise tuning.TuningError(f"`--batch_size` must be > 0, got {args.batch_size}.")
    rule = tuning.SelectionRule(args.max_overshoot, args.max_anchor_move, args.tie_tolerance)
    lambdas = tuning.parse_lambdas(args.lambdas)
    if not args.rank_features and not lambdas:
        tuning.make_grid(lambdas, [])  # raises: the grid is empty
    root, meta, holdout = _holdout(args, tuning)
    folders = []
    for path in args.policy_paths:
        folder, local = _scorer_folder(path)
        if args.write and not local:
            raise tuning.TuningError(f"`--write` changes the checkpoint's config.json, but {path} is a Hub scorer; "
                                     "download it to a folder (`hf download ...`) and tune that, or leave out --write.")
        folders.append((path, folder, _check_scorer(folder, path, meta, root, tuning)))

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ..policies.prefflow.configuration_prefflow import PrefflowConfig
    from ..policies.prefflow.loading import load_scorer

    if not args.rank_features:  # the grid, from the config alone: a bad schedule is refused before any model loads
        schedules = tuning.parse_schedules(args.schedules, PrefflowConfig.from_pretrained(folders[0][1]))
        candidates = tuning.make_grid(lambdas, schedules)

    dataset = LeRobotDataset(holdout["repo_id"], root=root, return_uint8=True)

    def load(folder: Path):
        try:
            return load_scorer(folder, base_path=args.base_path, device=args.device)
        except BaseResolutionError as err:
            raise tuning.TuningError(str(err)) from err

    if args.rank_features:
        rows = tuning.select_rows(dataset, args.max_windows, args.seed, roles=(1.0,))
        if not rows.n_windows:
            raise tuning.TuningError(f"{root} holds no pairs (windows) to score.")
        ranking = []
        for path, folder, _ in folders:
            policy, pre, _ = load(folder)
            metrics = tuning.heldout_pair_metrics(policy, pre, dataset, rows, args.batch_size, args.progress)
            ranking.append({"scorer": path, "feature_source": policy.config.feature_source, **metrics})
            del policy
        ranking.sort(key=lambda r: (r["bt_loss"], -r["pair_accuracy"]))
        print(f"\nheld-out pairs: {rows.n_windows} of {rows.total_windows} in {root} (takeover episodes "
              f"{holdout['takeover_episodes']}); ranked by Bradley–Terry loss (each scorer's own τ)")
        print(f"{'rank':<5} {'feature source':<22} {'pair accuracy':>13} {'BT loss':>8} {'margin':>8}  scorer")
        for i, r in enumerate(ranking, 1):
            print(f"{i:<5} {r['feature_source']:<22} {r['pair_accuracy']:>13.3f} {r['bt_loss']:>8.4f} "
                  f"{r['score_margin']:>8.3f}  {r['scorer']}")
        return {"ranking": ranking, "holdout": holdout}

    path, folder, overlap = folders[0]
    policy, pre, post = load(folder)
    cfg = policy.config
    rows = tuning.select_rows(dataset, args.max_windows, args.seed)
    if not rows.n_windows:
        raise tuning.TuningError(f"{root} holds no takeover windows; hold out episodes with takeovers "
                                 "(`prefflow-pairs --holdout_fraction=...`).")
    result = tuning.run_grid(policy, pre, post, dataset, rows, candidates, batch_size=args.batch_size,
                             seed=args.seed, progress=args.progress)
    if result.typical_gap is None:
        raise tuning.TuningError(f"The held-out windows of {root} show no human − robot gap (h = r everywhere): "
                                 "nothing to tune against.")
    chosen = rule.select(candidates, result.summaries, result.typical_gap)
    g = cfg.guidance
    previous = {"guidance": {"weight": g.weight, "schedule": g.schedule, "last_steps": g.last_steps}}
    record = tuning.tuning_record(
        result, rule, chosen, scorer=str(path), holdout=holdout, previous=previous,
        checks={"base_fingerprint": cfg.base_fingerprint, "overlap": overlap, "max_norm": g.max_norm,
                "scored_offset": cfg.scored_offset, "flow_steps":
                cfg.num_inference_steps or policy.backbone.num_inference_steps},
        lambdas=lambdas, schedules=[tuning.Candidate(1.0, s).schedule_name for s in schedules])
    pm = result.pair_metrics
    print(f"\nheld-out: {result.n_windows} windows (of {rows.total_windows}) and {result.n_anchors} anchors (of "
          f"{rows.total_anchors}) from {root}; takeover episodes {holdout['takeover_episodes']}")
    if pm["n_pairs"]:
        print(f"held-out pair accuracy {pm['pair_accuracy']:.3f}, Bradley–Terry loss {pm['bt_loss']:.4f} "
              f"({pm['n_pairs']} pairs)")
    repro = result.robot_chunk_reproduction
    print(f"median window gap ‖h − r‖ = {result.typical_gap:.4g} (action units); λ = 0 reproduces the recorded "
          f"robot chunks to {repro:.2g}")
    # Batches of another size than the conversion's round differently: on the quick preset's held-out windows
    # that left 1.4e-4 (0.7 % of the median gap) with the same base and step count, so only a larger difference
    # hints at another sampler.
    if repro is not None and repro > 5e-2 * result.typical_gap:
        print(f"note: λ = 0 is not the recorded robot chunk (the checkpoint samples with "
              f"{cfg.num_inference_steps or policy.backbone.num_inference_steps} flow steps; did the conversion "
              "use the base's own?). The metrics stay paired: r is this run's own λ = 0 sample.")
    if not overlap.get("checked"):
        print(f"note: the held-out episodes could not be checked against the scorer's training data "
              f"({overlap.get('reason')}).")
    print()
    print(tuning.format_table(result, rule, chosen))
    print(f"\nrule: {rule.text()}")
    choice = candidates[chosen]
    print(f"choice: {choice.label}" + (" (guidance off: no λ closed more of the gap within the bounds)"
                                        if choice.weight == 0 else ""))
    if choice.weight != 0:
        print("\nsafety view of the choice (|guided − base| on the scored window, action units, over held-out "
              "states):")
        print(tuning.format_safety(result.summaries[chosen]["safety"]))
    if args.write:
        tuning.write_choice(folder, choice, record)
        print(f"\nwrote {', '.join(f'guidance.{k}={v}' for k, v in choice.config_fields().items())} into "
              f"{folder / 'config.json'}"
              f" and the record into {folder / tuning.TUNING_FILE}; lerobot-eval --policy.path={folder} now uses it.")
    else:
        print("\n(pass --write to store the choice in the checkpoint's config.json)")
    return record


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ..tuning import TuningError

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        result = run(args)
        if args.save:
            Path(args.save).write_text(json.dumps(result, indent=2, default=str))
    except (TuningError, FileNotFoundError) as err:
        print(f"prefflow-tune: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
