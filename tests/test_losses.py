"""The objective's pure functions, checked against values derived by hand."""

import math

import pytest
import torch

from lerobot_prefflow.losses import (
    bradley_terry_loss,
    gradient_cap_loss,
    gradient_norm,
    pair_accuracy,
    total_preference_loss,
    zero_gradient_loss,
)


def test_bradley_terry_is_log2_at_equal_scores():
    s = torch.tensor([0.3, -1.2, 5.0])
    assert bradley_terry_loss(s, s).item() == pytest.approx(math.log(2))


def test_bradley_terry_falls_with_margin_and_ignores_shift():
    rejected = torch.zeros(3)
    losses = [bradley_terry_loss(torch.full((3,), m), rejected).item() for m in (-1.0, 0.0, 1.0, 3.0)]
    assert losses == sorted(losses, reverse=True)
    # −log σ(2) = log(1 + e^−2)
    assert losses[-2] == pytest.approx(math.log1p(math.exp(-1.0)))
    shifted = bradley_terry_loss(torch.tensor([1.0, 2.0]) + 7.0, torch.tensor([0.5, 2.5]) + 7.0)
    assert shifted.item() == pytest.approx(bradley_terry_loss(torch.tensor([1.0, 2.0]), torch.tensor([0.5, 2.5])).item())


def test_bradley_terry_temperature_scales_the_margin():
    # margin 2 at τ = 2 equals margin 1 at τ = 1
    assert bradley_terry_loss(torch.tensor([2.0]), torch.tensor([0.0]), temperature=2.0).item() == pytest.approx(
        bradley_terry_loss(torch.tensor([1.0]), torch.tensor([0.0])).item()
    )
    with pytest.raises(ValueError, match="temperature"):
        bradley_terry_loss(torch.zeros(1), torch.zeros(1), temperature=0.0)


def test_gradient_cap_is_zero_below_cap_and_squared_hinge_above():
    small = torch.full((2, 10, 4), 0.01)  # norm = 0.01·√40 ≈ 0.063
    assert gradient_cap_loss(small, small, max_norm=1.0).item() == 0.0
    big = torch.zeros(1, 10, 4)
    big[0, 0, 0] = 3.0  # norm 3 → (3 − 1)² = 4
    assert gradient_cap_loss(big, small[:1], max_norm=1.0).item() == pytest.approx(4.0 / 2)
    assert gradient_cap_loss(big, big, max_norm=1.0).item() == pytest.approx(4.0)


def test_zero_gradient_loss_is_mean_squared_norm():
    grads = torch.zeros(2, 10, 4)
    grads[0, 0, 0] = 3.0
    grads[1, 1, 1] = 4.0
    assert zero_gradient_loss(grads).item() == pytest.approx((9 + 16) / 2)
    assert gradient_norm(grads).tolist() == pytest.approx([3.0, 4.0])


def test_total_and_accuracy():
    assert total_preference_loss(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(3.0), 0.5, 0.1).item() == \
        pytest.approx(1.0 + 1.0 + 0.3)
    assert pair_accuracy(torch.tensor([1.0, 0.0, 2.0]), torch.tensor([0.0, 0.0, 3.0])).item() == pytest.approx(1 / 3)


def test_each_row_is_partnered_with_the_next_row_of_another_episode():
    from lerobot_prefflow.losses import other_episode_partner

    partner, found = other_episode_partner(torch.tensor([3, 3, 5, 7, 7]))
    assert partner.tolist() == [2, 2, 3, 0, 0] and found.all()
    partner, found = other_episode_partner(torch.tensor([4, 4]))
    assert not found.any()  # one episode only: no cross-state negative exists


def test_cross_state_loss_is_bradley_terry_of_own_over_other():
    from lerobot_prefflow.losses import cross_state_loss

    own, other = torch.tensor([2.0, 0.0]), torch.tensor([0.0, 0.0])
    assert cross_state_loss(own, other).item() == pytest.approx(bradley_terry_loss(own, other).item())
    assert cross_state_loss(own, own).item() == pytest.approx(math.log(2))
