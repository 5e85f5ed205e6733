"""Table IV's controls on tiny models: constant correction and shuffled context (policy wrappers), randomised
labels (a pairs-dataset transform), and the removed config fields they replaced."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import torch

from lerobot_prefflow.backbones.protocol import EncodedObservation
from lerobot_prefflow.experiments.controls import (
    ConstantCorrection,
    ContextShuffle,
    mean_pair_difference,
    normalised_offset,
    offset_actions,
    shuffled_context,
    split_controls,
)
from lerobot_prefflow.experiments.label_flips import flipped_pairs, write_label_flipped_pairs
from lerobot_prefflow.data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE
from lerobot_prefflow.guidance import sample_guided_chunk
from lerobot_prefflow.guidance_config import GuidanceConfig

from .conftest import ACTION_DIM, make_policy, raw_batch


def _noise(seed: int = 0, batch: int = 4) -> torch.Tensor:
    return torch.randn(batch, 50, 32, generator=torch.Generator().manual_seed(seed))


def test_constant_correction_shifts_every_action_by_offset_times_scale(base_dir, processors):
    pre, _ = processors
    batch = pre(raw_batch())
    offset = [0.1, -0.2, 0.05, 0.3]
    base = make_policy(base_dir, inference_mode="base")
    shifted = ConstantCorrection(make_policy(base_dir, inference_mode="base"), offset, 1.5)
    plain = base.predict_action_chunk(batch, noise=_noise())
    moved = shifted.predict_action_chunk(batch, noise=_noise())
    assert torch.equal(plain, base.base.predict_action_chunk(batch, noise=_noise()))  # base mode is pi05 itself
    # The old `action_offset` field's behaviour, exactly: the base's chunk plus scale · offset on every action.
    assert torch.equal(moved, plain + 1.5 * torch.tensor(offset))
    assert torch.allclose((moved - plain)[:, :, 1], torch.full((4, 50), -0.3))  # every step of every chunk
    assert torch.equal(offset_actions(plain, None), plain)
    # select_action (lerobot-eval's path) executes the shifted chunk's first n_action_steps.
    torch.manual_seed(3)
    first = [shifted.select_action(batch) for _ in range(shifted.config.n_action_steps)]
    torch.manual_seed(3)
    expected = base.predict_action_chunk(batch) + 1.5 * torch.tensor(offset)
    assert all(torch.equal(a, expected[:, i]) for i, a in enumerate(first))
    assert shifted.name == "prefflow" and shifted.backbone is shifted.policy.backbone  # the rest is delegated
    with pytest.raises(ValueError, match="one offset per action dim"):
        ConstantCorrection(base, [0.1, 0.2])


def test_shuffled_context_guides_with_another_rows_features(base_dir, processors):
    pre, _ = processors
    batch = pre(raw_batch())
    own = make_policy(base_dir, guidance=GuidanceConfig(weight=2.0))
    shuffled = shuffled_context(make_policy(base_dir, guidance=GuidanceConfig(weight=2.0)))
    assert all(torch.equal(a, b) for a, b in zip(own.scorer.state_dict().values(),
                                                 shuffled.scorer.state_dict().values(), strict=True))
    got = shuffled.predict_action_chunk(batch, noise=_noise(1))
    encoded = own.backbone.encode(batch)
    rolled = dataclasses.replace(encoded, tokens=encoded.tokens.roll(1, 0), mask=encoded.mask.roll(1, 0))
    expected = sample_guided_chunk(own.backbone, encoded, own.scorer, own.guidance(), noise=_noise(1),
                                   scorer_encoded=rolled)[:, :, :ACTION_DIM]
    assert torch.equal(got, expected)  # row i was guided by row i − 1's conditioning, sampled from its own
    assert not torch.equal(got, own.predict_action_chunk(batch, noise=_noise(1)))
    # A batch of one reads another episode's features, kept from the latest batch of several.
    one = {k: v[1:2] if torch.is_tensor(v) or isinstance(v, list) else v for k, v in batch.items()}
    alone = shuffled.predict_action_chunk(one, noise=_noise(1)[1:2])
    assert not torch.equal(alone, own.predict_action_chunk(one, noise=_noise(1)[1:2]))


def test_shuffled_context_at_lambda_zero_is_the_base(base_dir, processors):
    pre, _ = processors
    batch = pre(raw_batch())
    policy = shuffled_context(make_policy(base_dir, guidance=GuidanceConfig(weight=0.0)))
    assert torch.equal(policy.predict_action_chunk(batch, noise=_noise(2)),
                       policy.base.predict_action_chunk(batch, noise=_noise(2)))
    with pytest.raises(ValueError, match="inference_mode=guided"):
        shuffled_context(make_policy(base_dir, inference_mode="rerank"))


def test_context_shuffle_is_a_derangement_and_a_batch_of_one_reads_another_row():
    tokens = torch.arange(3 * 2 * 4, dtype=torch.float32).reshape(3, 2, 4)
    mask = torch.ones(3, 2, dtype=torch.bool)
    shuffle = ContextShuffle()
    one = EncodedObservation(tokens[1:2].clone(), mask[1:2], None)
    with pytest.raises(ValueError, match="batches of ≥ 2 episodes"):
        shuffle(one)
    out = shuffle(EncodedObservation(tokens, mask, sampler_state="kept"))
    assert torch.equal(out.tokens, tokens[[2, 0, 1]]) and out.sampler_state == "kept"
    # Alone, row 1's episode reads the row after its own (nearest) one in the last batch of several: row 2.
    alone = shuffle(EncodedObservation(tokens[1:2] + 0.01, mask[1:2], None))
    assert torch.equal(alone.tokens, tokens[2:3])


def test_mean_pair_difference_and_its_normalised_offset(pairs_dir, processors):
    pre, _ = processors
    human, robot = [], []
    for f in sorted((pairs_dir / "data").rglob("*.parquet")):
        df = pd.read_parquet(f)
        for role, h, r in zip(list(df[ROLE]), list(df[HUMAN_CHUNK]), list(df[ROBOT_CHUNK]), strict=True):
            if float(np.asarray(role).reshape(-1)[0]) == 1.0:
                human.append(np.stack(list(h)))
                robot.append(np.stack(list(r)))
    human, robot = np.stack(human), np.stack(robot)
    raw = mean_pair_difference(pairs_dir)
    assert raw.shape == (ACTION_DIM,)
    assert np.allclose(raw.numpy(), (human - robot).reshape(-1, ACTION_DIM).mean(0), atol=1e-5)
    assert np.allclose(mean_pair_difference(pairs_dir, scored_steps=3).numpy(),
                       (human - robot)[:, :3].reshape(-1, ACTION_DIM).mean(0), atol=1e-5)
    # In normalised units it is the mean difference of the normalised chunks (the normalisers are affine).
    normalised = pre({**raw_batch(len(human)), HUMAN_CHUNK: torch.as_tensor(human, dtype=torch.float32),
                      ROBOT_CHUNK: torch.as_tensor(robot, dtype=torch.float32)})
    expected = (normalised[HUMAN_CHUNK] - normalised[ROBOT_CHUNK]).reshape(-1, ACTION_DIM).mean(0)
    assert np.allclose(normalised_offset(pre, raw), expected.numpy(), atol=1e-4)


def test_benchmark_overrides_split_into_config_overrides_and_a_wrapper(base_dir):
    config, wrap = split_controls({"inference_mode": "base", "action_offset": [0.1, -0.2, 0.0, 0.4],
                                   "action_offset_scale": 0.5})
    assert config == {"inference_mode": "base"}
    wrapped = wrap(make_policy(base_dir, inference_mode="base"))
    assert isinstance(wrapped, ConstantCorrection) and (wrapped.offset, wrapped.scale) == ([0.1, -0.2, 0.0, 0.4], 0.5)
    config, wrap = split_controls({"guidance.weight": 2.0, "shuffle_context": True})
    assert config == {"guidance.weight": 2.0} and wrap is shuffled_context
    assert split_controls({"guidance.weight": 1.0, "shuffle_context": False}) == ({"guidance.weight": 1.0}, None)


def test_label_flips_are_deterministic_and_near_the_fraction():
    idx = torch.arange(10_000)
    flips = flipped_pairs(idx, 0.3, seed=0)
    assert torch.equal(flips, flipped_pairs(idx, 0.3, seed=0))
    assert not torch.equal(flips, flipped_pairs(idx, 0.3, seed=1))
    assert abs(flips.float().mean().item() - 0.3) < 0.02
    assert not flipped_pairs(idx, 0.0, seed=0).any() and flipped_pairs(idx, 1.0, seed=0).all()
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        flipped_pairs(idx, 1.5, seed=0)


def _rows(root):
    frames = pd.concat([pd.read_parquet(f) for f in sorted((root / "data").rglob("*.parquet"))])
    return {int(i): (float(np.asarray(r).reshape(-1)[0]), np.stack(list(h)), np.stack(list(b)))
            for i, r, h, b in zip(frames["index"], frames[ROLE], frames[HUMAN_CHUNK], frames[ROBOT_CHUNK],
                                  strict=True)}


def test_label_flipped_pairs_swap_the_same_pairs_for_the_same_seed(pairs_dir, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = write_label_flipped_pairs(pairs_dir, tmp_path / "a", 0.5, seed=0)
    again = write_label_flipped_pairs(pairs_dir, tmp_path / "b", 0.5, seed=0)
    other = write_label_flipped_pairs(pairs_dir, tmp_path / "c", 0.5, seed=7)
    assert info == again and info["flipped_indices"] != other["flipped_indices"]
    original, flipped = _rows(pairs_dir), _rows(tmp_path / "a")
    pairs = [i for i, (role, _, _) in original.items() if role == 1.0]
    expected = {i for i, f in zip(pairs, flipped_pairs(torch.tensor(pairs), 0.5, 0).tolist(), strict=True) if f}
    assert set(info["flipped_indices"]) == expected and 0 < len(expected) < len(pairs) == info["pairs"]
    for i, (role, human, robot) in original.items():
        h, r = flipped[i][1], flipped[i][2]
        swap = i in expected
        assert np.array_equal(h, robot if swap else human) and np.array_equal(r, human if swap else robot)
        assert role == 1.0 or not swap  # anchors are never flipped
    dataset = LeRobotDataset("local/a", root=tmp_path / "a")  # still a LeRobot dataset lerobot-train reads
    assert len(dataset) == len(original)


def test_removed_fields_in_an_old_config_json_migrate_or_refuse(base_dir, tmp_path):
    import json

    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

    make_policy(base_dir).save_pretrained(tmp_path)
    raw = json.loads((tmp_path / "config.json").read_text())
    old = {"label_flip_fraction": 0.5, "label_flip_seed": 0, "action_offset": None, "action_offset_scale": 1.0,
           "shuffle_context": False}  # every checkpoint written before the move has these keys
    (tmp_path / "config.json").write_text(json.dumps({**raw, **old}))
    cfg = PrefflowConfig.from_pretrained(str(tmp_path))  # what LeRobotPolicyAdapter (the benchmark) calls
    assert isinstance(cfg, PrefflowConfig) and not any(hasattr(cfg, k) for k in old)
    assert cfg.pretrained_path == tmp_path
    for bad, names in ((("shuffle_context", True), "shuffled_context"), (("action_offset", [0.1] * 4), "ConstantCorrection")):
        (tmp_path / "config.json").write_text(json.dumps({**raw, **old, bad[0]: bad[1]}))
        with pytest.raises(ValueError, match=f"`{bad[0]}=.*{names}"):
            PrefflowConfig.from_pretrained(str(tmp_path))
    (tmp_path / "config.json").write_text(json.dumps(raw))
    with pytest.raises(SystemExit):  # as a flag, draccus rejects it itself
        PreTrainedConfig.from_pretrained(str(tmp_path), cli_overrides=["--shuffle_context=true"])
