"""`prefflow-tune` and the held-out split: closed-form metrics, the selection rule on cases with a known answer
(a toy base that always re-predicts its chunk, a quadratic scorer whose optimum is the human chunk, a scorer that
ignores the state), `prefflow-pairs --holdout_fraction` by episode, the CLI end to end on a tiny pi05_small, the
model card's tuning section and bad inputs."""

from __future__ import annotations

import glob
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from lerobot_prefflow import tuning
from lerobot_prefflow.backbones.protocol import NOISE_AT_1, EncodedObservation
from lerobot_prefflow.data.pairs_config import PairsError
from lerobot_prefflow.data.schema import (
    HUMAN_CHUNK,
    ROBOT_CHUNK,
    ROLE,
    ROLE_ANCHOR,
    ROLE_PAIR,
    SEED,
    SOURCE_EPISODE,
    SOURCE_FRAME,
)
from lerobot_prefflow.data.split import choose_holdout, source_episodes
from lerobot_prefflow.guidance import Guidance
from lerobot_prefflow.guidance_config import GuidanceConfig
from lerobot_prefflow.guidance_schedule import GuidanceSchedule
from lerobot_prefflow.tuning import Candidate, SelectionRule, TuningError, gap_metrics

CAMS = ["observation.images.wrist", "observation.images.front"]


# ------------------------------------------------------------------------------------------------ pure metrics
def test_gap_metrics_closed_form():
    g = torch.Generator().manual_seed(0)
    r, d, u = (torch.randn(3, 5, 2, generator=g, dtype=torch.float64) for _ in range(3))
    u = u - ((u * d).sum((1, 2), keepdim=True) / (d * d).sum((1, 2), keepdim=True)) * d  # u ⟂ d per window
    alpha = torch.tensor([0.3, 1.0, 1.7], dtype=torch.float64)[:, None, None]
    m = gap_metrics(r, r + d, r + alpha * d + 0.5 * u)
    assert torch.allclose(m["gap_closed"], alpha.flatten())
    assert torch.allclose(m["overshoot"], torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64))
    assert torch.allclose(m["drift"], 0.5 * u.flatten(1).norm(dim=1) / d.flatten(1).norm(dim=1))
    assert torch.allclose(m["gap"], d.flatten(1).norm(dim=1)) and m["valid"].all()
    same = gap_metrics(r, r, r + 1)  # no correction to close: left out, ratios 0
    assert not same["valid"].any() and (same["gap_closed"] == 0).all()
    assert torch.allclose(tuning.anchor_move(r, r + 3 * d), 3 * d.flatten(1).norm(dim=1))


def summary(gap, overshoot=0.0, anchor=0.0):
    return {"gap_closed_mean": gap, "overshoot_mean": overshoot, "anchor_move_mean": anchor}


def test_rule_maximises_gap_within_bounds_and_ties_to_the_smaller_lambda():
    rule = SelectionRule(max_overshoot=0.25, max_anchor_move=0.25, tie_tolerance=0.01)
    c = GuidanceSchedule("constant")
    cands = [Candidate(0.0, c), Candidate(0.5, c), Candidate(1.0, c), Candidate(2.0, c),
             Candidate(4.0, GuidanceSchedule("posthoc"))]
    sums = [summary(0.0), summary(0.4, anchor=0.1), summary(0.6, anchor=0.2), summary(0.605, anchor=0.24),
            summary(0.9, overshoot=0.3)]
    assert rule.select(cands, sums, typical_gap=1.0) == 2  # λ=2 is within the tolerance of λ=1: the smaller wins
    assert rule.violations(sums[4], 1.0) == ["mean overshoot 0.3 > 0.25"]
    sums[2] = summary(0.6, anchor=0.3)  # λ=1 now moves the anchors too far
    assert "anchor move" in rule.violations(sums[2], 1.0)[0] and rule.select(cands, sums, 1.0) == 3
    far = [summary(0.0)] + [summary(g, anchor=5.0) for g in (0.4, 0.6, 0.605)] + [summary(0.9, 0.3)]
    assert rule.select(cands, far, typical_gap=None) == 2  # no window gap: the anchor bound is not checked
    no_anchor = [summary(0.0)] + [summary(g, anchor=None) for g in (0.4, 0.6, 0.605)] + [summary(0.9, 0.3)]
    assert rule.select(cands, no_anchor, 1.0) == 2
    nothing = [summary(0.0)] + [summary(0.005)] * 3 + [summary(0.9, 0.3)]
    assert rule.select(cands, nothing, 1.0) == 0  # nothing beats the base by more than the tolerance: guidance off
    same_lambda = [Candidate(0.0, c), Candidate(1.0, GuidanceSchedule("ramp")), Candidate(1.0, c)]
    assert rule.select(same_lambda, [summary(0.0), summary(0.5), summary(0.5)], 1.0) == 1  # the schedule listed first
    with pytest.raises(TuningError, match="must be ≥ 0"):
        SelectionRule(max_overshoot=-1)


def test_grid_parsing_and_empty_grid():
    config = SimpleNamespace(guidance=GuidanceConfig(schedule="ramp", last_steps=2))
    assert tuning.parse_lambdas("0.5, 1,2,1,0") == [0.5, 1.0, 2.0]
    assert tuning.parse_schedules(None, config) == [GuidanceSchedule("ramp", last_steps=2)]  # the config's own
    assert tuning.parse_schedules("last,last:3,posthoc", config) == [
        GuidanceSchedule("last", 2), GuidanceSchedule("last", 3), GuidanceSchedule("posthoc")]
    grid = tuning.make_grid([0.5, 2.0], [GuidanceSchedule("constant"), GuidanceSchedule("posthoc")])
    assert [c.label for c in grid] == ["λ=0 (base)", "λ=0.5 constant", "λ=0.5 posthoc", "λ=2 constant",
                                       "λ=2 posthoc"]
    assert Candidate(3.0, GuidanceSchedule("last", 2)).config_fields() == {
        "weight": 3.0, "schedule": "last", "last_steps": 2}
    for bad, message in (("a", "not a number"), ("-1", "≥ 0")):
        with pytest.raises(TuningError, match=message):
            tuning.parse_lambdas(bad)
    with pytest.raises(TuningError, match="grid is empty"):
        tuning.make_grid(tuning.parse_lambdas(""), [GuidanceSchedule()])
    with pytest.raises(TuningError, match="unknown schedule"):
        tuning.parse_schedules("linear", config)
    with pytest.raises(TuningError, match=r"guidance\.step_weights"):
        tuning.parse_schedules("custom", config)


# ------------------------------------------------------------------------------------------------ known answers
K, H, A, T = 3, 5, 2, 5  # scored steps, chunk, action dims, flow steps


class PerfectBase:
    """A base that always re-predicts its chunk r (carried in the state): v(x, t) = (x − r)/t, so the clean
    estimate â0 = x − t·v is r at every flow step. Guidance then survives only from the last flow step (earlier
    pushes are re-predicted away): g − r = λ·w_{T−1}/T·∇F for the flow schedules, λ·∇F for `posthoc`."""

    time_convention = NOISE_AT_1
    chunk_size, padded_action_dim, action_dim, conditioning_dim, num_inference_steps = H, A + 1, A, K * A, T
    device = torch.device("cpu")

    def encode(self, batch):
        r = batch["observation.state"].view(-1, H, A).float()
        target = torch.cat([r, torch.zeros(r.shape[0], H, 1)], dim=-1)  # padded action dims
        tokens = batch[HUMAN_CHUNK][:, :K].flatten(1)[:, None, :].float()  # what the quadratic scorer reads
        return EncodedObservation(tokens, torch.ones(r.shape[0], 1, dtype=torch.bool), target)

    def velocity(self, encoded, x_t, t):
        return (x_t - encoded.sampler_state) / t[:, None, None]


class QuadraticScorer(nn.Module):
    """F(s, a) = −½‖a − h(s)‖²: its optimum is the human chunk of the state, ∇F = h − a."""

    scored_steps, action_dim = K, A

    def project_context(self, tokens):
        return tokens

    def precompute_keys_values(self, context):
        return None

    def optimum(self, context):
        return context[:, 0].view(-1, K, A)

    def forward(self, context, mask, actions, keys_values=None):
        return -0.5 * (actions - self.optimum(context)).square().sum((1, 2))


class StateBlindScorer(QuadraticScorer):
    """F(s, a) = −½‖a − c‖²: the same pull at every state."""

    def __init__(self, c):
        super().__init__()
        self.c = c

    def optimum(self, context):
        return self.c.expand(context.shape[0], K, A)


class ToyDataset(torch.utils.data.Dataset):
    def __init__(self, items):
        self.items = items
        self.meta = SimpleNamespace(camera_keys=[], features={"action": {"names": ["x", "y"]}})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def units(x):  # the toy's action units: normalised · 2 + 1
    return x * 2 + 1


def toy_preprocessor(raw):
    out = dict(raw)
    for key in (HUMAN_CHUNK, ROBOT_CHUNK):
        out[key] = (raw[key] - 1) / 2
    return out


def toy_setup(signs, n_anchors=2, seed=0):
    """Windows with r = 0 and h = ±u (one sign each), anchors with r = h = 0 (the expert agrees with the base)."""
    u = torch.tensor([[0.4, -0.2], [0.1, 0.3], [-0.5, 0.2]])
    items, roles = [], []
    for i, s in enumerate(list(signs) + [0] * n_anchors):
        role = ROLE_PAIR if i < len(signs) else ROLE_ANCHOR
        h = s * u
        items.append({"observation.state": torch.zeros(H * A), HUMAN_CHUNK: units(h),
                      ROBOT_CHUNK: units(torch.zeros(K, A)) if role == ROLE_PAIR else torch.zeros(K, A),
                      ROLE: torch.tensor(role), SEED: torch.tensor(1000 + i if role == ROLE_PAIR else -1),
                      SOURCE_EPISODE: torch.tensor(i // 2), SOURCE_FRAME: torch.tensor(i % 2)})
        roles.append(role)
    rows = tuning.HeldOutRows(list(range(len(items))), roles, [i // 2 for i in range(len(items))],
                              [i % 2 for i in range(len(items))], len(signs), n_anchors)
    return ToyDataset(items), rows, u


def toy_policy(scorer, max_norm=None):
    config = SimpleNamespace(scored_steps=K, scored_offset=0, num_inference_steps=None, temperature=1.0)
    return SimpleNamespace(config=config, backbone=PerfectBase(), scorer=scorer, eval=lambda: None,
                           guidance=lambda: Guidance(weight=1.0, scored_steps=K, max_norm=max_norm))


GRID = tuning.make_grid([0.5, 1, 2, 4, 8], [GuidanceSchedule("constant"), GuidanceSchedule("posthoc")])


def by_label(result):
    return dict(zip((c.label for c in result.candidates), result.summaries, strict=True))


def test_quadratic_scorer_closes_a_predictable_share_and_the_rule_picks_it():
    dataset, rows, u = toy_setup([1] * 6 + [-1] * 2)
    result = tuning.run_grid(toy_policy(QuadraticScorer()), toy_preprocessor, units, dataset, rows, GRID,
                             batch_size=4, progress=False)
    s = by_label(result)
    for lam in (0.5, 1, 2, 4, 8):
        assert s[f"λ={lam:g} posthoc"]["gap_closed_mean"] == pytest.approx(lam, abs=1e-5)
        assert s[f"λ={lam:g} constant"]["gap_closed_mean"] == pytest.approx(lam / T, abs=1e-5)  # w_{T−1}/T
        assert s[f"λ={lam:g} posthoc"]["overshoot_mean"] == pytest.approx(max(0.0, lam - 1), abs=1e-5)
        assert s[f"λ={lam:g} posthoc"]["drift_mean"] == pytest.approx(0.0, abs=1e-5)
        assert s[f"λ={lam:g} posthoc"]["anchor_move_mean"] == pytest.approx(0.0, abs=1e-6)  # ∇F = 0 at h = r
    assert s["λ=0 (base)"]["gap_closed_mean"] == 0.0
    assert result.typical_gap == pytest.approx(2 * float(u.norm()), rel=1e-5)  # action units
    assert result.robot_chunk_reproduction < 1e-5  # λ = 0 is the recorded robot chunk
    assert result.pair_metrics["pair_accuracy"] == 1.0
    assert result.pair_metrics["bt_loss"] == pytest.approx(-math.log(1 / (1 + math.exp(-0.5 * float(u.square().sum())))),
                                                           rel=1e-4)
    chosen = SelectionRule().select(result.candidates, result.summaries, result.typical_gap)
    assert result.candidates[chosen] == Candidate(1.0, GuidanceSchedule("posthoc"))  # all the gap, no overshoot
    safety = s["λ=1 posthoc"]["safety"]
    assert [d["max"] for d in safety["per_dim"]] == pytest.approx((2 * u.abs()).amax(0).tolist(), rel=1e-5)
    assert safety["largest_move"]["role"] == "window" and safety["clip_share"] is None  # no cap set
    assert safety["per_dim"][0]["name"] == "x" and safety["states"] == 10


def test_scorer_that_ignores_the_state_is_held_back_by_the_anchors():
    dataset, rows, u = toy_setup([1] * 6 + [-1] * 2)
    c = 0.5 * u  # the mean correction: right on average, wrong on a quarter of the windows and on every anchor
    result = tuning.run_grid(toy_policy(StateBlindScorer(c)), toy_preprocessor, units, dataset, rows, GRID,
                             batch_size=4, progress=False)
    s = by_label(result)
    for lam in (0.5, 1, 2):
        assert s[f"λ={lam:g} posthoc"]["gap_closed_mean"] == pytest.approx(0.25 * lam, abs=1e-5)  # (6·½ − 2·½)/8
        assert s[f"λ={lam:g} posthoc"]["anchor_move_mean"] == pytest.approx(lam * float(u.norm()), rel=1e-5)
        assert s[f"λ={lam:g} constant"]["anchor_move_mean"] == pytest.approx(lam / T * float(u.norm()), rel=1e-5)
    rule = SelectionRule(max_anchor_move=0.3)  # anchors may move 0.3 × the window gap 2‖u‖ (action units)
    assert any("anchor move" in v for v in rule.violations(s["λ=1 posthoc"], result.typical_gap))
    chosen = rule.select(result.candidates, result.summaries, result.typical_gap)
    # feasible: posthoc λ ≤ 0.6 (λ = 0.5: gap 0.125), constant λ ≤ 3 (λ = 2: gap 0.1): the posthoc step wins
    assert result.candidates[chosen] == Candidate(0.5, GuidanceSchedule("posthoc"))
    blind_best = result.summaries[chosen]["gap_closed_mean"]
    quad = tuning.run_grid(toy_policy(QuadraticScorer()), toy_preprocessor, units, dataset, rows, GRID[:3],
                           batch_size=10, progress=False)
    assert quad.summaries[2]["gap_closed_mean"] > blind_best  # reading the state closes more of the gap


def test_clip_share_counts_the_flow_steps_where_the_cap_binds():
    dataset, rows, _ = toy_setup([1] * 4, n_anchors=1)
    grid = tuning.make_grid([1.0], [GuidanceSchedule("constant"), GuidanceSchedule("posthoc")])
    result = tuning.run_grid(toy_policy(QuadraticScorer(), max_norm=1e-3), toy_preprocessor, units, dataset,
                             rows, grid, progress=False)
    for s in result.summaries[1:]:  # windows have ∇F = h − r ≠ 0 (capped), the anchor ∇F = 0 (not)
        assert s["safety"]["clip_share"] == pytest.approx(4 / 5)
    assert result.summaries[1]["safety"]["guided_steps"] == 5 * T and result.summaries[2]["safety"]["guided_steps"] == 5


# ------------------------------------------------------------------------------------------------ the split
def test_choose_holdout_is_seeded_by_episode_and_never_all():
    eps = list(range(10))
    held = choose_holdout(eps, 0.2, seed=0)
    assert len(held) == 2 and held == choose_holdout(list(reversed(eps)), 0.2, seed=0)
    assert held != choose_holdout(eps, 0.2, seed=1) or held != choose_holdout(eps, 0.2, seed=2)
    assert len(choose_holdout(eps, 0.01, 0)) == 1 and len(choose_holdout(eps, 0.99, 0)) == 9
    assert choose_holdout([3], 0.5, 0) == [] and choose_holdout(eps, 0.0, 0) == []


T_, F_ = True, False


def pairs_args(d: Path, out: Path, *extra) -> list[str]:
    return ["--takeovers.repo_id=local/rollout_tune", f"--takeovers.root={d / 'takeovers'}",
            "--demos.repo_id=local/demos_tune", f"--demos.root={d / 'demos'}", f"--policy.path={d / 'base'}",
            "--policy.device=cpu", "--output.repo_id=local/pairs_tune", f"--output.root={out}", "--progress=false",
            "--output.use_videos=false", *extra]


def table(root: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(f) for f in sorted(glob.glob(str(root / "data" / "*" / "*.parquet")))],
                     ignore_index=True)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """4 takeover episodes (2 windows each), 2 demo episodes, a tiny base; converted with half held out."""
    from lerobot_prefflow.data.convert import run
    from lerobot_prefflow.data.testing import write_demo_dataset, write_takeover_dataset
    from lerobot_prefflow.policies.pi05_small.checkpoint import write_pi05_small_checkpoint
    from lerobot_prefflow.scripts import prefflow_pairs

    d = tmp_path_factory.mktemp("tune")
    write_takeover_dataset(d / "takeovers", [[T_] * 11] * 3 + [[F_] + [T_] * 11], repo_id="local/rollout_tune",
                           image_size=32)
    write_demo_dataset(d / "demos", [10, 10], repo_id="local/demos_tune", image_size=32)
    write_pi05_small_checkpoint(d / "base", CAMS, 10, 4, image_size=32)
    result = run(prefflow_pairs.parse_args(pairs_args(d, d / "pairs", "--holdout_fraction=0.5")))
    return d, result


def test_holdout_split_by_episode_without_overlap(converted):
    d, result = converted
    train, held = d / "pairs", d / "pairs_holdout"
    assert result["holdout"] == str(held)
    sides = {}
    for root, side in ((train, "train"), (held, "holdout")):
        df = table(root)
        role = np.asarray(df[ROLE].tolist()).reshape(-1)
        episodes = np.asarray(df[SOURCE_EPISODE].tolist()).reshape(-1)
        meta = json.loads((root / "meta" / "prefflow_pairs.json").read_text())
        split = meta["split"]
        assert split["side"] == side and split["holdout_repo_id"] == "local/pairs_tune_holdout"
        assert sorted(set(episodes[role == ROLE_PAIR].tolist())) == sorted(split[side]["takeover_episodes"])
        assert sorted(set(episodes[role == ROLE_ANCHOR].tolist())) == sorted(split[side]["demo_episodes"])
        assert source_episodes(meta) == {k: split[side][k] for k in ("takeover_episodes", "demo_episodes")}
        assert meta["stats"]["pairs_written"] == int((role == ROLE_PAIR).sum())
        sides[side] = split
    assert sides["train"] == {**sides["holdout"], "side": "train"}  # both record both sides
    t, h = (set(sides["train"][s]["takeover_episodes"]) for s in ("train", "holdout"))
    assert not t & h and t | h == {0, 1, 2, 3} and len(h) == 2
    dt, dh = (set(sides["train"][s]["demo_episodes"]) for s in ("train", "holdout"))
    assert not dt & dh and dt | dh == {0, 1}
    assert result["stats"]["pairs_written"] + result["holdout_stats"]["pairs_written"] == 8
    assert not [p.name for p in d.iterdir() if p.name.startswith(".")]  # no work folder, lock or partial left


def test_holdout_bad_options_are_refused(converted, tmp_path):
    from lerobot_prefflow.data.convert import run
    from lerobot_prefflow.scripts import prefflow_pairs

    d, _ = converted
    (tmp_path / "out_holdout").mkdir()
    with pytest.raises(PairsError, match="held-out output .* already exists"):
        run(prefflow_pairs.parse_args(pairs_args(d, tmp_path / "out", "--holdout_fraction=0.5")))
    with pytest.raises(PairsError, match=r"in \[0, 1\)"):
        run(prefflow_pairs.parse_args(pairs_args(d, tmp_path / "o2", "--holdout_fraction=1.0")))
    with pytest.raises(PairsError, match="only 1 episode has windows"):
        run(prefflow_pairs.parse_args(pairs_args(d, tmp_path / "o3", "--holdout_fraction=0.5",
                                                 "--takeovers.episodes=[0]")))


# ------------------------------------------------------------------------------------------------ the CLI
def make_scorer(d: Path, name: str, train_root: Path | None, **overrides) -> Path:
    """A scorer checkpoint folder as lerobot-train saves it (weights untrained; enough for the mechanics)."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
    from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    torch.manual_seed(0)
    config = PrefflowConfig(base_path=str(d / "base"), device="cpu", push_to_hub=False,
                            output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))}, **overrides)
    folder = d / name / "pretrained_model"
    PrefflowPolicy(config).save_pretrained(folder)
    pre, post = make_prefflow_pre_post_processors(config)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    if train_root is not None:
        (folder / "train_config.json").write_text(json.dumps(
            {"dataset": {"repo_id": "local/pairs_tune", "root": str(train_root)}, "steps": 10}))
    return folder


@pytest.fixture(scope="module")
def scorer(converted):
    d, _ = converted
    return make_scorer(d, "scorer", d / "pairs")


def tune(*args):
    from lerobot_prefflow.scripts import prefflow_tune

    return prefflow_tune.run(prefflow_tune.build_parser().parse_args(["--progress=false", *args]))


def test_cli_tunes_on_held_out_pairs_and_writes_the_choice(converted, scorer, capsys):
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefflow.scripts import prefflow_tune

    d, _ = converted
    before = json.loads((scorer / "config.json").read_text())
    assert before["guidance"]["weight"] == 1.0
    rc = prefflow_tune.main([f"--policy.path={scorer.parent}", f"--holdout.root={d / 'pairs_holdout'}",
                             "--lambdas=0.5,2", "--schedules=constant,posthoc", "--write", "--progress=false"])
    out = capsys.readouterr().out
    assert rc == 0 and "gap closed" in out and "rule: maximise the mean share" in out and "choice: λ=" in out
    record = json.loads((scorer / "tuning.json").read_text())
    after = json.loads((scorer / "config.json").read_text())
    assert after["guidance"]["weight"] == record["choice"]["guidance"]["weight"] != 1.0
    assert after["guidance"]["schedule"] == record["choice"]["guidance"]["schedule"]
    assert {k: v for k, v in after.items() if k != "guidance"} == {k: v for k, v in before.items() if k != "guidance"}
    assert {k: v for k, v in after["guidance"].items() if k not in ("weight", "schedule")} == \
        {k: v for k, v in before["guidance"].items() if k not in ("weight", "schedule")}
    assert PreTrainedConfig.from_pretrained(scorer).guidance.weight == record["choice"]["guidance"]["weight"]
    assert [c["label"] for c in record["candidates"]] == ["λ=0 (base)", "λ=0.5 constant", "λ=0.5 posthoc",
                                                          "λ=2 constant", "λ=2 posthoc"]
    assert record["grid"] == {"lambdas": [0.5, 2.0], "schedules": ["constant", "posthoc"]}
    held = json.loads((d / "pairs_holdout" / "meta" / "prefflow_pairs.json").read_text())["split"]["holdout"]
    assert record["holdout"]["takeover_episodes"] == held["takeover_episodes"]
    assert record["holdout"]["windows_evaluated"] == 4 and record["holdout"]["anchors_evaluated"] == 1
    assert record["checks"]["overlap"]["checked"] is True
    assert record["checks"]["robot_chunk_reproduction_max_abs"] < 1e-4  # λ = 0 with the pair's seed: its robot chunk
    assert record["rule"]["max_overshoot"] == 0.25 and record["heldout_pair_metrics"]["n_pairs"] == 4
    guided = record["candidates"][4]["safety"]
    assert len(guided["per_dim"]) == 4 and guided["per_dim"][0]["name"] == "joint_0.pos"
    assert all(0 <= x["p50"] <= x["p90"] <= x["max"] for x in guided["per_dim"])


def test_card_shows_held_out_tuning(converted, scorer):
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefflow.hub.card import render_model_card

    record = {
        "rule": {"text": "maximise the mean share of the gap"},
        "holdout": {"repo_id": "alice/pairs_holdout", "takeover_episodes": [2, 5], "windows_evaluated": 40,
                    "anchors_evaluated": 10, "median_window_gap": 0.5},
        "heldout_pair_metrics": {"pair_accuracy": 0.8, "bt_loss": 0.41, "n_pairs": 40},
        "candidates": [
            {"label": "λ=0 (base)", "gap_closed_mean": 0.0, "overshoot_mean": 0.0, "drift_mean": 0.0,
             "anchor_move_mean": 0.0, "safety": {"clip_share": None}, "feasible": True, "violations": []},
            {"label": "λ=2 constant", "gap_closed_mean": 0.6, "overshoot_mean": 0.05, "drift_mean": 0.2,
             "anchor_move_mean": 0.01, "safety": {"clip_share": 0.125}, "feasible": True, "violations": []},
            {"label": "λ=8 constant", "gap_closed_mean": 1.4, "overshoot_mean": 0.5, "drift_mean": 0.3,
             "anchor_move_mean": 0.05, "safety": {"clip_share": 0.5}, "feasible": False,
             "violations": ["mean overshoot 0.5 > 0.25"]}],
        "choice": {"label": "λ=2 constant", "guidance": {"weight": 2.0, "schedule": "constant"}},
        "safety": {"per_dim": [{"dim": 0, "name": "x", "p50": 0.01, "p90": 0.02, "max": 0.03}],
                   "clip_share": 0.125, "capped": True, "largest_move": {"value": 0.03, "dim": 0, "chunk_step": 4,
                                                                          "role": "anchor", "episode": 5, "frame": 7}},
        "checks": {"max_norm": 0.5, "overlap": {"checked": True}},
    }
    config = PreTrainedConfig.from_pretrained(scorer)
    text = str(render_model_card(config, repo_id="alice/scorer", tuning=record))
    assert "## Held-out tuning (prefflow-tune)" in text
    assert "on 40 takeover windows and 10 demo anchors of `alice/pairs_holdout`" in text
    assert "none of them in the scorer's training pairs" in text and "**λ=2 constant**" in text
    assert "| candidate | gap closed (mean) | overshoot (mean) | drift (mean) | anchor move (mean) | clip share " \
           "| feasible |" in text
    assert "| **λ=2 constant** (chosen) | 0.600 | 0.050 | 0.200 | 0.01 | 0.125 | yes |" in text
    assert "| λ=8 constant | 1.400 | 0.500 | 0.300 | 0.05 | 0.500 | no: mean overshoot 0.5 > 0.25 |" in text
    assert "| 0 (x) | 0.01 | 0.02 | 0.03 |" in text and "binds on 12.5% of guided flow steps" in text
    assert "largest move 0.03 (dim 0, chunk step 4, anchor of episode 5 frame 7)" in text
    assert "Held-out pair accuracy 0.800, Bradley-Terry loss 0.4100 (40 pairs)" in text
    assert "Not tuned on held-out takeovers" in str(render_model_card(config))



def test_prefflow_push_stages_tuning_json_and_its_card(converted, scorer, tmp_path):
    """The checkpoint the CLI tuned (written by the test above, else tuned here) is published with its record."""
    from lerobot_prefflow.policies.prefflow.publishing import stage_checkpoint

    d, _ = converted
    if not (scorer / "tuning.json").is_file():
        tune(f"--policy.path={scorer}", f"--holdout.root={d / 'pairs_holdout'}", "--lambdas=0.5,2",
             "--schedules=constant,posthoc", "--write")
    record = json.loads((scorer / "tuning.json").read_text())
    staged = tmp_path / "staged"
    stage_checkpoint(scorer, staged, repo_id="alice/scorer", compute_metrics=False)
    assert json.loads((staged / "tuning.json").read_text()) == record
    card = (staged / "README.md").read_text()
    assert "## Held-out tuning (prefflow-tune)" in card and "| λ=2 posthoc |" in card
    assert f"**{record['choice']['label']}** (chosen)" in card


def test_rank_features_on_held_out_pairs(converted, scorer):
    d, _ = converted
    other = make_scorer(d, "scorer_embeddings", d / "pairs", feature_source="prefix_embeddings")
    result = tune(f"--policy.path={scorer}", f"--policy.path={other}", f"--holdout.root={d / 'pairs_holdout'}",
                  "--rank_features")
    ranking = result["ranking"]
    assert {r["feature_source"] for r in ranking} == {"prefix_hidden_states", "prefix_embeddings"}
    assert [r["bt_loss"] for r in ranking] == sorted(r["bt_loss"] for r in ranking)
    assert all(r["n_pairs"] == 4 and 0 <= r["pair_accuracy"] <= 1 for r in ranking)


def test_bad_inputs_name_the_fix(converted, scorer, tmp_path):
    d, _ = converted
    holdout = f"--holdout.root={d / 'pairs_holdout'}"

    def variant(name, edit_config=None, train_root=None):
        folder = tmp_path / name
        shutil.copytree(scorer, folder)
        (folder / "tuning.json").unlink(missing_ok=True)
        if edit_config:
            config = json.loads((folder / "config.json").read_text())
            config.update(edit_config)
            (folder / "config.json").write_text(json.dumps(config))
        if train_root is not None:
            (folder / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": "x/y",
                                                                             "root": str(train_root)}}))
        return folder

    other_base = variant("other_base", {"base_fingerprint": "sha256:" + "0" * 64})
    with pytest.raises(TuningError, match=r"were sampled from base .*`prefflow-pairs --policy\.path="):
        tune(f"--policy.path={other_base}", holdout)
    overlapping = variant("overlap", train_root=d / "pairs_holdout")  # trained on the held-out pairs themselves
    with pytest.raises(TuningError, match=r"overlap the scorer's training data .* --holdout_fraction"):
        tune(f"--policy.path={overlapping}", holdout)
    with pytest.raises(TuningError, match="overlap"):  # the training side as "held-out" data
        tune(f"--policy.path={scorer}", f"--holdout.root={d / 'pairs'}")
    for grid in ("--lambdas=", "--lambdas=0"):
        with pytest.raises(TuningError, match="grid is empty"):
            tune(f"--policy.path={scorer}", holdout, grid)
    with pytest.raises(TuningError, match="unknown schedule"):
        tune(f"--policy.path={scorer}", holdout, "--schedules=linear")
    with pytest.raises(TuningError, match="--rank_features"):
        tune(f"--policy.path={scorer}", f"--policy.path={scorer}", holdout)
    no_meta = tmp_path / "no_meta"
    shutil.copytree(d / "pairs_holdout", no_meta)
    (no_meta / "meta" / "prefflow_pairs.json").unlink()
    with pytest.raises(TuningError, match="no meta/prefflow_pairs.json.*--holdout_fraction"):
        tune(f"--policy.path={scorer}", f"--holdout.root={no_meta}")
    with pytest.raises(TuningError, match="--holdout.root"):
        tune(f"--policy.path={scorer}")


def test_entry_point_is_declared():
    import tomllib

    root = Path(__file__).resolve().parents[1]
    scripts = tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["prefflow-tune"] == "lerobot_prefflow.scripts.prefflow_tune:main"
