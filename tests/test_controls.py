"""Table IV's controls on tiny models: constant correction and shuffled context."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import torch

from lerobot_prefflow.backbones.protocol import EncodedObservation
from lerobot_prefflow.controls import ContextShuffle, mean_pair_difference, normalised_offset, offset_actions
from lerobot_prefflow.data.schema import HUMAN_CHUNK, ROBOT_CHUNK, ROLE
from lerobot_prefflow.guidance import sample_guided_chunk

from .conftest import ACTION_DIM, make_policy, raw_batch


def _noise(seed: int = 0, batch: int = 4) -> torch.Tensor:
    return torch.randn(batch, 50, 32, generator=torch.Generator().manual_seed(seed))


def test_constant_correction_shifts_every_action_by_offset_times_scale(base_dir, processors):
    pre, _ = processors
    batch = pre(raw_batch())
    offset = [0.1, -0.2, 0.05, 0.3]
    base = make_policy(base_dir, inference_mode="base")
    shifted = make_policy(base_dir, inference_mode="base", action_offset=offset, action_offset_scale=1.5)
    plain = base.predict_action_chunk(batch, noise=_noise())
    moved = shifted.predict_action_chunk(batch, noise=_noise())
    assert torch.equal(plain, base.base.predict_action_chunk(batch, noise=_noise()))  # base mode is pi05 itself
    assert torch.equal(moved, plain + 1.5 * torch.tensor(offset))
    assert torch.allclose((moved - plain)[:, :, 1], torch.full((4, 50), -0.3))  # every step of every chunk
    assert torch.equal(offset_actions(plain, None), plain)
    with pytest.raises(ValueError, match="one offset per action dim"):
        make_policy(base_dir, action_offset=[0.1, 0.2])


def test_shuffled_context_guides_with_another_rows_features(base_dir, processors):
    pre, _ = processors
    batch = pre(raw_batch())
    own = make_policy(base_dir, guidance_weight=2.0)
    shuffled = make_policy(base_dir, guidance_weight=2.0, shuffle_context=True)
    assert all(torch.equal(a, b) for a, b in zip(own.scorer.state_dict().values(),
                                                 shuffled.scorer.state_dict().values(), strict=True))
    got = shuffled.predict_action_chunk(batch, noise=_noise(1))
    encoded = own.backbone.encode(batch)
    rolled = dataclasses.replace(encoded, tokens=encoded.tokens.roll(1, 0), mask=encoded.mask.roll(1, 0))
    expected = sample_guided_chunk(own.backbone, encoded, own.scorer, own.guidance(), noise=_noise(1),
                                   scorer_encoded=rolled)[:, :, :ACTION_DIM]
    assert torch.equal(got, expected)  # row i was guided by row i − 1's conditioning, sampled from its own
    assert not torch.equal(got, own.predict_action_chunk(batch, noise=_noise(1)))


def test_shuffled_context_at_lambda_zero_is_the_base(base_dir, processors):
    pre, _ = processors
    batch = pre(raw_batch())
    policy = make_policy(base_dir, guidance_weight=0.0, shuffle_context=True)
    assert torch.equal(policy.predict_action_chunk(batch, noise=_noise(2)),
                       policy.base.predict_action_chunk(batch, noise=_noise(2)))
    with pytest.raises(ValueError, match="inference_mode=guided"):
        make_policy(base_dir, shuffle_context=True, inference_mode="rerank")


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


def test_the_controls_parse_as_lerobot_cli_overrides(base_dir, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefflow.sim.takeovers import cli_overrides

    make_policy(base_dir).save_pretrained(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(str(tmp_path), cli_overrides=cli_overrides(
        {"inference_mode": "base", "action_offset": [0.1, -0.2, 0.0, 0.4], "action_offset_scale": 0.5,
         "shuffle_context": False}))
    assert cfg.action_offset == [0.1, -0.2, 0.0, 0.4] and cfg.action_offset_scale == 0.5
    cfg = PreTrainedConfig.from_pretrained(str(tmp_path), cli_overrides=cli_overrides({"shuffle_context": True}))
    assert cfg.shuffle_context is True
