"""Turning takeover recordings (+ expert demos) into the pairs dataset `prefflow` trains on (`prefflow-pairs`).

    prefflow-pairs --takeovers.repo_id=<user/rollout_x> [--takeovers.root=DIR] \\
        --demos.repo_id=<user/demos> [--demos.root=DIR] \\
        --policy.path=<the frozen pi05 the takeovers were recorded with> \\
        --output.repo_id=<user/pairs_x> [--output.root=DIR] [--output.push_to_hub=true] [--scored_steps=10] [--seed=0] \\
        [--holdout_fraction=0.2 [--holdout_seed=0]]   # + <output.root>_holdout: whole held-out episodes (split.py)

Several processes (`accelerate launch [--cpu] --num_processes N -m lerobot_prefflow.scripts.prefflow_pairs ...`)
each sample the robot chunks of a shard of the takeover episodes; the main process then writes the one output
dataset. Each finished episode is kept in a work folder next to the output (`.<name>.prefflow-work`, see
`work.py`), so `--resume` after a kill skips it; the output folder itself only appears, complete, at the very end.
A lock beside it (`.<name>.prefflow-lock`) makes a second converter on the same output refuse. Damaged input
(unreadable files, NaN/inf, a flag that is not 0/1, empty episodes, undecodable videos) is refused before the base
is loaded (`sources.py`). See docs/pairs.md and docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path

from ..atomic import replace_folder
from .card import card_values, push_dataset, render_card
from .distributed import Distributed
from .pairs_config import PairsConfig, PairsError, output_paths, validate_args
from .plan import make_plan
from .segments import find_cuts
from .split import holdout_location, split_plan
from .sources import Source
from .windows import format_histogram
from .work import WORK_FORMAT, open_work_folder, output_lock, sample_units
from .writer import use_videos_for, write_output

logger = logging.getLogger("prefflow-pairs")


def summary_table(stats: dict, scored_steps: int, scored_offset: int = 0) -> str:
    rows = [
        ("takeover episodes", stats["takeover_episodes"]),
        ("  corrections-only", stats["corrections_only_episodes"]),
        ("  mixed (autonomous + takeover)", stats["mixed_episodes"]),
        ("  without any takeover frame", stats["episodes_without_takeover"]),
        ("joins split (segments file / state jumps)", f"{stats.get('joins_split', 0)} "
                                                      f"({stats.get('joins_from_segments_file', 0)} / "
                                                      f"{stats.get('joins_from_state_jumps', 0)})"),
        ("takeover segments", stats["segments"]),
        ("takeover frames", stats["takeover_frames"]),
        (f"windows (K={scored_steps})", stats["windows"]),
        ("pairs written", stats.get("pairs_written", stats["windows"])),
        ("demo episodes", stats["demo_episodes"]),
        ("anchors written", stats.get("anchors_written", stats["anchors"])),
        ("output episodes", stats.get("output_episodes", "-")),
        (f"skipped: segments shorter than {scored_offset + scored_steps} frames",
         f"{stats['segments_shorter_than_k']} ({stats['frames_in_short_segments']} frames)"),
        ("skipped: episodes without takeover", stats["episodes_without_takeover"]),
        (f"skipped: demo episodes shorter than {scored_offset + scored_steps} frames",
         stats["demo_episodes_shorter_than_k"]),
    ]
    if "windows_sampled" in stats:
        rate = f", {stats['windows_per_s']:.1f} windows/s" if stats["windows_sampled"] else ""
        rows.append(("robot-chunk sampling", f"{stats['windows_sampled']} windows in {stats['sampling_s']:.1f} s"
                                             f"{rate} (main process; others sample their shards in parallel)"))
    width = max(len(r[0]) for r in rows)
    lines = ["", "prefflow-pairs summary", "-" * (width + 14)]
    lines += [f"{name:<{width}}  {value}" for name, value in rows]
    lines += [f"segment-length histogram (a window needs {scored_offset + scored_steps} frames):",
              format_histogram(stats["segment_lengths"], scored_offset + scored_steps), ""]
    return "\n".join(lines)


def _check_output_location(cfg: PairsConfig, root: Path, work: Path, inputs: Sequence[Path]) -> bool:
    """Returns True when the output already exists complete and --resume was given (nothing to do)."""
    for src in inputs:
        if root == src or src in root.parents or root in src.parents:
            raise PairsError(f"The output {root} overlaps the input dataset {src}; inputs are never modified, "
                             "choose another `--output.root`.")
    if root.exists() and not cfg.overwrite:
        if cfg.resume and (root / "meta" / "info.json").is_file() and not work.exists():
            return True
        if not cfg.resume:
            raise PairsError(f"The output {root} already exists. Pass `--overwrite=true` to replace it, "
                             "`--resume=true` to finish an interrupted conversion, or choose another `--output.root`.")
    if work.exists() and not (cfg.resume or cfg.overwrite):
        raise PairsError(f"An interrupted conversion left {work}. Pass `--resume=true` to continue it (finished "
                         "episodes are kept) or `--overwrite=true` to start over.")
    return False


def _check_holdout_location(cfg: PairsConfig, holdout: Path, inputs: Sequence[Path], resuming: bool) -> None:
    for src in inputs:
        if holdout == src or src in holdout.parents or holdout in src.parents:
            raise PairsError(f"The held-out output {holdout} (`<output.root>_holdout`) overlaps the input dataset "
                             f"{src}; choose another `--output.root`.")
    if holdout.exists() and not (cfg.overwrite or resuming):
        raise PairsError(f"The held-out output {holdout} already exists. Pass `--overwrite=true` to replace it, or "
                         "choose another `--output.root`.")


def run(cfg: PairsConfig) -> dict:
    validate_args(cfg)
    dist = Distributed()
    root, work = output_paths(cfg)
    # One converter per output: the main process holds `.<name>.prefflow-lock` from here to the end.
    with output_lock(root) if dist.is_main else contextlib.nullcontext():
        return _convert(cfg, dist, root, work)


def _convert(cfg: PairsConfig, dist: Distributed, root: Path, work: Path) -> dict:
    takeovers = Source(cfg.takeovers, "takeover", cfg.takeovers.intervention_key, needs_flag=True,
                       read_states=cfg.takeovers.max_state_step is not None)
    demos = Source(cfg.demos, "demo") if cfg.demos.repo_id else None
    inputs = [takeovers.root] + ([demos.root] if demos else [])
    holdout_root, holdout_repo_id = holdout_location(root, cfg.output.repo_id)
    if _check_output_location(cfg, root.resolve(), work, [p.resolve() for p in inputs]):
        if cfg.holdout_fraction > 0 and not (holdout_root / "meta" / "info.json").is_file():
            raise PairsError(f"{root} is complete but has no held-out dataset {holdout_root}; convert again with "
                             "`--overwrite=true --holdout_fraction=...`.")
        print(f"{root} is already complete; nothing to resume.")
        return {"output": str(root), "already_complete": True}
    if cfg.holdout_fraction > 0:
        _check_holdout_location(cfg, holdout_root.resolve(), [p.resolve() for p in inputs], cfg.resume)

    t = cfg.takeovers
    cuts, join_counts = find_cuts(takeovers, t.segments_file, t.max_state_step, t.state_step_dims,
                                  converting_subset=t.episodes is not None)
    plan = make_plan(takeovers, demos, cfg.scored_steps, cfg.stride, cfg.demos.stride, cfg.scored_offset, cuts)
    plan.stats.update(join_counts)
    span = cfg.scored_offset + cfg.scored_steps  # frames a window needs
    if plan.stats["windows"] == 0:
        raise PairsError(
            f"No complete window of K={cfg.scored_steps} consecutive takeover frames"
            + (f" after an offset of --scored_offset={cfg.scored_offset}" if cfg.scored_offset else "")
            + f" in `{takeovers.repo_id}` ({plan.stats['segments']} segments, flag `{takeovers.flag_key}`). "
            f"Segment-length histogram (a window needs {span} frames):\n"
            f"{format_histogram(plan.stats['segment_lengths'], span)}\n"
            "Lower `--scored_steps` (and train with the same `--policy.scored_steps`) or record longer takeovers."
        )

    split = None
    if cfg.holdout_fraction > 0:
        if len(plan.units) < 2:
            raise PairsError(f"`--holdout_fraction={cfg.holdout_fraction}` holds out whole takeover episodes, but only "
                             f"{len(plan.units)} episode has windows; record more takeover episodes or convert "
                             "without a held-out set (`--holdout_fraction=0`).")
        split = split_plan(plan, cfg.holdout_fraction, cfg.holdout_seed)

    # The first and last frame each episode contributes, decoded before the base is loaded: a missing or damaged
    # camera file stops the run here, naming episode, frame and file (values, flags and files were checked on open).
    takeovers.probe({u.episode: u.starts for u in plan.units})
    if demos is not None:
        demos.probe(plan.anchors)

    from .robot_chunks import RobotChunkSampler, base_fps, check_base_compatible, describe_base

    sampler = RobotChunkSampler(cfg.policy.path, cfg.policy.revision, device=cfg.policy.device or dist.device)
    expected_fps = cfg.policy.fps or base_fps(sampler.resolved)
    cameras = check_base_compatible(sampler.config, takeovers.features, takeovers.fps,
                                    f"The takeover dataset `{takeovers.repo_id}`", expected_fps)
    if demos is not None:
        check_base_compatible(sampler.config, demos.features, demos.fps, f"The demo dataset `{demos.repo_id}`",
                              expected_fps or takeovers.fps)
        for key in [*cameras, "observation.state", "action"]:
            a, b = takeovers.features.get(key), demos.features.get(key)
            if a and b and tuple(a["shape"]) != tuple(b["shape"]):
                raise PairsError(f"`{key}` has shape {tuple(a['shape'])} in the takeovers but {tuple(b['shape'])} "
                                 "in the demos; they go into one dataset, so record them alike.")
            # Same size, other meaning (e.g. joint targets against Cartesian ones): the names tell, where both
            # recorders wrote them. A base checkpoint stores shapes only, so against the base only size is checked.
            if a and b and a.get("names") and b.get("names") and a["names"] != b["names"]:
                raise PairsError(f"`{key}` is named {a['names']} in the takeovers but {b['names']} in the demos: "
                                 "another action/state space. Record both with the robot the base was trained on.")
    base = {**describe_base(sampler), "cameras": cameras}
    plan_record = {
        "format": WORK_FORMAT, "scored_steps": cfg.scored_steps, "scored_offset": cfg.scored_offset,
        "stride": cfg.stride, "seed": cfg.seed, "segments_file": t.segments_file,
        "max_state_step": t.max_state_step, "state_step_dims": t.state_step_dims,
        "cuts": {str(e): c for e, c in cuts.items()},
        "batch_size": cfg.policy.batch_size, "intervention_key": takeovers.flag_key,
        "takeovers": takeovers.describe(), "demos": demos.describe() if demos else None,
        "demos_stride": cfg.demos.stride, "base": {k: base[k] for k in ("path", "revision", "fingerprint")},
        "output_repo_id": cfg.output.repo_id, "use_videos": cfg.output.use_videos,
        "units": [[u.episode, len(u.starts)] for u in plan.units],
    }
    # The main process sets up the work folder; every process then works on the same plan.
    plan_id = open_work_folder(work, plan_record, cfg.overwrite) if dist.is_main else None
    dist.barrier()

    shard = plan.units[dist.rank::dist.world]
    progress = cfg.progress
    timing = sample_units(cfg, takeovers, shard, work, sampler, cameras, dist.rank, progress)
    dist.barrier()
    if not dist.is_main:
        return {"rank": dist.rank, **timing}

    del sampler
    use_videos = use_videos_for(cfg, takeovers, cameras)

    def finish(side_plan, name: str, repo_id: str, split_side: str | None) -> tuple[Path, dict]:
        """Write one dataset (its frames, card and meta) inside the work folder."""
        dest = write_output(cfg, takeovers, demos, side_plan, work, cameras, base["action_dim"], progress, name,
                            repo_id)
        n_out = len(side_plan.units) + len(side_plan.anchors)
        values = card_values(cfg, takeovers, demos, side_plan, base, use_videos, n_out)
        (dest / "README.md").write_text(render_card({**values, "repo_id": repo_id}))
        side_stats = dict(side_plan.stats)
        side_stats.update({"pairs_written": side_stats["windows"], "anchors_written": side_stats["anchors"],
                           "output_episodes": n_out})
        side_stats["windows_sampled"], side_stats["sampling_s"] = timing["windows_sampled"], timing["sampling_s"]
        side_stats["windows_per_s"] = timing["windows_sampled"] / max(timing["sampling_s"], 1e-9)
        meta = {"plan_id": plan_id, "plan": plan_record, "base": base,
                "stats": {k: v for k, v in side_stats.items() if k != "segment_lengths"}}
        if split_side is not None:
            meta["split"] = {**split[2], "side": split_side, "train_repo_id": cfg.output.repo_id,
                             "holdout_repo_id": holdout_repo_id, "train_root": str(root),
                             "holdout_root": str(holdout_root)}
        (dest / "meta" / "prefflow_pairs.json").write_text(json.dumps(meta, indent=1, default=str))
        return dest, side_stats

    if split is None:
        dest, stats = finish(plan, "dataset", cfg.output.repo_id, None)
    else:
        dest, stats = finish(split[0], "dataset", cfg.output.repo_id, "train")
        holdout_dest, holdout_stats = finish(split[1], "dataset_holdout", holdout_repo_id, "holdout")
        # The held-out side moves first: the training output (with no work folder left) is what marks a finished
        # conversion, so a kill between the two moves leaves a conversion that `--resume` completes.
        replace_folder(holdout_dest, holdout_root)
    replace_folder(dest, root)
    shutil.rmtree(work, ignore_errors=True)
    url = holdout_url = None
    if cfg.output.push_to_hub:
        url = push_dataset(root, cfg.output.repo_id, cfg.output.private)
        if split is not None:
            holdout_url = push_dataset(holdout_root, holdout_repo_id, cfg.output.private)
    # the table counts every window of the conversion; "pairs written" those of the training side
    print(summary_table({**stats, "windows": plan.stats["windows"]}, cfg.scored_steps, cfg.scored_offset))
    print(f"pairs dataset: {root}" + (f"  (pushed to {url})" if url else ""))
    if split is not None:
        held = split[2]["holdout"]
        print(f"held-out pairs dataset: {holdout_root}" + (f"  (pushed to {holdout_url})" if holdout_url else "")
              + f"  ({holdout_stats['windows']} pairs from takeover episodes {held['takeover_episodes']}, "
              f"{holdout_stats['anchors']} anchors from demo episodes {held['demo_episodes']}); tune with "
              f"`prefflow-tune --policy.path=<trained scorer> --holdout.root={holdout_root}`")
    print(f"train: lerobot-train --policy.type=prefflow --policy.base_path={cfg.policy.path} "
          f"--dataset.repo_id={cfg.output.repo_id} --dataset.root={root} --policy.scored_steps={cfg.scored_steps} "
          f"--policy.scored_offset={cfg.scored_offset} ...")
    result = {"output": str(root), "stats": stats, "url": url, **timing}
    if split is not None:
        result.update(holdout=str(holdout_root), holdout_stats=holdout_stats, split=split[2])
    return result
