"""The cross-view place loss (models.losses.place_contrastive_loss)."""

import math

import pytest
import torch
import torch.nn.functional as F

from models.errors import ShapeError
from models.losses import place_contrastive_loss


def _unit(*rows: list[float]) -> torch.Tensor:
    return F.normalize(torch.tensor(rows, dtype=torch.float32), dim=1)


def test_it_is_the_cross_entropy_of_the_positive_among_the_kept_entries():
    views = _unit([1.0, 0.2, 0.0])
    bank = _unit([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    none = torch.zeros(1, 3, dtype=torch.bool)
    logits = (views @ bank.T)[0] / 0.1
    want = -(logits[0] - torch.logsumexp(logits, 0))
    torch.testing.assert_close(place_contrastive_loss(views, bank, torch.tensor([0]), none, 0.1), want)
    # an ignored entry leaves the softmax: only the positive and the third remain
    ignore = torch.tensor([[False, True, False]])
    kept = logits[[0, 2]]
    torch.testing.assert_close(
        place_contrastive_loss(views, bank, torch.tensor([0]), ignore, 0.1), -(kept[0] - torch.logsumexp(kept, 0))
    )
    # ignoring the positive itself is overruled: it is always in its own softmax
    everything = torch.ones(1, 3, dtype=torch.bool)
    assert float(place_contrastive_loss(views, bank, torch.tensor([0]), everything, 0.1)) == pytest.approx(0.0)


def test_it_falls_as_a_view_moves_from_another_place_to_its_own():
    bank = _unit([1.0, 0.0], [0.0, 1.0])
    none = torch.zeros(1, 2, dtype=torch.bool)
    losses = [
        float(place_contrastive_loss(_unit([math.cos(a), math.sin(a)]), bank, torch.tensor([0]), none))
        for a in (1.4, 1.0, 0.5, 0.0)
    ]
    assert losses == sorted(losses, reverse=True) and losses[-1] < 0.01 < 1.0 < losses[0]


def test_its_gradient_pulls_the_view_towards_its_own_place():
    view = _unit([0.6, 0.8]).requires_grad_(True)
    bank = _unit([1.0, 0.0], [0.0, 1.0])
    place_contrastive_loss(view, bank, torch.tensor([0]), torch.zeros(1, 2, dtype=torch.bool)).backward()
    assert view.grad is not None
    step = view.detach() - 0.1 * view.grad
    assert float(step[0, 0]) > 0.6 and float(step[0, 1]) < 0.8


def test_shapes_and_temperature_are_checked():
    bank = _unit([1.0, 0.0], [0.0, 1.0])
    with pytest.raises(ShapeError, match="views"):
        place_contrastive_loss(torch.zeros(1, 3), bank, torch.tensor([0]), torch.zeros(1, 2, dtype=torch.bool))
    with pytest.raises(ShapeError, match="ignore"):
        place_contrastive_loss(_unit([1.0, 0.0]), bank, torch.tensor([0]), torch.zeros(1, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="temperature"):
        place_contrastive_loss(_unit([1.0, 0.0]), bank, torch.tensor([0]), torch.zeros(1, 2, dtype=torch.bool), 0.0)
