import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.errors import ShapeError
from models.losses import edl_valid_mask, embedding_distance_loss, kl_divergence, reconstruction_loss


def drive_triplets(b: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Positions of frames i, i+2, i+12 on random curved drives, (B, 3) each, float64."""
    g = torch.Generator().manual_seed(seed)
    start = torch.randn(b, 3, generator=g, dtype=torch.float64) * 20
    vel = torch.randn(b, 3, generator=g, dtype=torch.float64)
    acc = torch.randn(b, 3, generator=g, dtype=torch.float64) * 0.05
    pos = [start + vel * t + acc * t * t for t in (0.0, 2.0, 12.0)]
    return pos[0], pos[1], pos[2]


def isometric_embedding(p: torch.Tensor, basis: torch.Tensor, scale: float = 1.0, shift: float = 0.0) -> torch.Tensor:
    """Positions mapped into D dims by an orthonormal basis: distances scale exactly by ``scale``."""
    return scale * p @ basis + shift


@pytest.fixture
def basis() -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(32, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64))
    return q.T  # (3, 32), orthonormal rows


def test_perfect_ratio_gives_zero(basis):
    p_i, p_a, p_b = drive_triplets()
    E = [isometric_embedding(p, basis, scale=0.37, shift=1.5) for p in (p_i, p_a, p_b)]
    loss = embedding_distance_loss(*E, p_i, p_a, p_b, eps=0.0)
    assert float(loss) == pytest.approx(0.0, abs=1e-18)


@settings(max_examples=12, deadline=None)
@given(scale=st.floats(1e-2, 1e3), seed=st.integers(0, 10_000))
def test_scaling_all_embeddings_leaves_the_loss_unchanged(scale, seed):
    p_i, p_a, p_b = drive_triplets(seed=seed)
    g = torch.Generator().manual_seed(seed)
    E = [torch.randn(16, 32, generator=g, dtype=torch.float64) for _ in range(3)]
    base = embedding_distance_loss(*E, p_i, p_a, p_b, eps=1e-12)
    scaled = embedding_distance_loss(*(e * scale for e in E), p_i, p_a, p_b, eps=1e-12)
    assert float(base) > 1e-3  # random codes have the wrong ratio
    assert float(scaled) == pytest.approx(float(base), rel=1e-7)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), shift=st.floats(-100.0, 100.0))
def test_translating_all_embeddings_leaves_the_loss_unchanged(seed, shift):
    p_i, p_a, p_b = drive_triplets(seed=seed)
    g = torch.Generator().manual_seed(seed)
    E = [torch.randn(16, 32, generator=g, dtype=torch.float64) for _ in range(3)]
    offset = torch.randn(32, generator=g, dtype=torch.float64) * shift
    base = embedding_distance_loss(*E, p_i, p_a, p_b)
    moved = embedding_distance_loss(*(e + offset for e in E), p_i, p_a, p_b)
    assert float(moved) == pytest.approx(float(base), rel=1e-6)


def test_loss_is_nonnegative_where_the_printed_difference_is_negative(basis):
    # eq. (1) as printed is r_E^2 - r_p^2; with r_E < r_p that is negative, and a "loss"
    # that rewards collapsing E_i onto E_b. The squared form must stay positive there.
    p_i, p_a, p_b = drive_triplets()
    E_a, E_b = (isometric_embedding(p, basis) for p in (p_a, p_b))
    E_i = E_b + 0.5 * (isometric_embedding(p_i, basis) - E_b)  # r_E = r_p / 2
    loss = embedding_distance_loss(E_i, E_a, E_b, p_i, p_a, p_b)
    r_e2 = (E_i - E_b).pow(2).sum(-1) / (E_a - E_b).pow(2).sum(-1)
    r_p2 = (p_i - p_b).pow(2).sum(-1) / (p_a - p_b).pow(2).sum(-1)
    assert float((r_e2 - r_p2).mean()) < 0
    assert float(loss) > 0
    assert float(loss) == pytest.approx(float(((r_e2 - r_p2) ** 2).mean()), rel=1e-6)


def test_wrong_ratio_is_positive_and_falls_toward_the_right_ratio(basis):
    p_i, p_a, p_b = drive_triplets()
    E_a, E_b = (isometric_embedding(p, basis) for p in (p_a, p_b))
    target = isometric_embedding(p_i, basis)
    losses = []
    for t in (0.0, 0.25, 0.5, 0.75, 1.0):  # E_i moves from 3x too far to the right place
        E_i = E_b + (3.0 - 2.0 * t) * (target - E_b)
        losses.append(float(embedding_distance_loss(E_i, E_a, E_b, p_i, p_a, p_b)))
    assert losses[0] > 0
    assert all(a > b for a, b in itertools.pairwise(losses))
    assert losses[-1] == pytest.approx(0.0, abs=1e-12)

    # and plain gradient descent on the embeddings reduces it
    E = [e.clone().requires_grad_(True) for e in (E_b + 3.0 * (target - E_b), E_a, E_b)]
    opt = torch.optim.Adam(E, lr=0.05)
    first = None
    for _ in range(100):
        loss = embedding_distance_loss(*E, p_i, p_a, p_b)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(embedding_distance_loss(*E, p_i, p_a, p_b).detach()) < 0.1 * first


def test_gradients_are_finite_at_the_eps_guard():
    p_i, p_a, p_b = drive_triplets(4)
    E_b = torch.randn(4, 8, dtype=torch.float64)
    E_a = E_b.clone().requires_grad_(True)  # E_{i+a} == E_{i+b}: the denominator is 0
    E_i = E_b.clone().requires_grad_(True)  # and E_i == E_{i+b} too
    E_b.requires_grad_(True)
    loss = embedding_distance_loss(E_i, E_a, E_b, p_i, p_a, p_b)
    loss.backward()
    assert torch.isfinite(loss)
    for e in (E_i, E_a, E_b):
        assert e.grad is not None and torch.isfinite(e.grad).all()


def test_standing_still_triplets_are_masked():
    p_i, p_a, p_b = drive_triplets(6)
    p_a = p_a.clone()
    p_a[2] = p_b[2] + 1e-4  # the car stood still from i+2 to i+12
    E = [torch.randn(6, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(k)) for k in range(3)]
    mask = edl_valid_mask(p_i, p_a, p_b)
    assert mask.tolist() == [True, True, False, True, True, True]
    keep = mask
    full = embedding_distance_loss(*E, p_i, p_a, p_b)
    only_valid = embedding_distance_loss(*(e[keep] for e in E), p_i[keep], p_a[keep], p_b[keep])
    assert torch.isfinite(full)
    assert float(full) == pytest.approx(float(only_valid), rel=1e-9)


def test_all_degenerate_gives_a_zero_that_backpropagates():
    p = torch.zeros(3, 3, dtype=torch.float64)
    E = [torch.randn(3, 8, dtype=torch.float64).requires_grad_(True) for _ in range(3)]
    loss = embedding_distance_loss(*E, p, p, p)
    loss.backward()
    assert float(loss.detach()) == 0.0
    assert all(e.grad is not None and float(e.grad.abs().sum()) == 0.0 for e in E)


def test_edl_shape_errors_say_what_they_got():
    p = torch.zeros(4, 3)
    with pytest.raises(ShapeError, match=r"got \(4, 8\) and \(4, 9\)"):
        embedding_distance_loss(torch.zeros(4, 8), torch.zeros(4, 9), torch.zeros(4, 8), p, p, p)
    q = torch.zeros(4, 2)
    with pytest.raises(ShapeError, match=r"expected \(B, 3\), got \(4, 2\)"):
        embedding_distance_loss(torch.zeros(4, 8), torch.zeros(4, 8), torch.zeros(4, 8), q, q, q)


def test_kl_divergence_closed_form():
    mu = torch.zeros(2, 5)
    logvar = torch.zeros(2, 5)
    assert float(kl_divergence(mu, logvar)) == 0.0
    mu = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    logvar = torch.tensor([[0.0, 0.0], [np.log(4.0), 0.0]], dtype=torch.float32)
    # row 0: 0.5 * 1 = 0.5; row 1: 0.5 * (4 - 1 - ln 4); mean over rows
    expected = (0.5 + 0.5 * (4.0 - 1.0 - np.log(4.0))) / 2
    assert float(kl_divergence(mu, logvar)) == pytest.approx(expected, rel=1e-6)


def test_reconstruction_loss_is_the_mean_absolute_error():
    a = torch.zeros(2, 3, 4, 5)
    b = torch.full((2, 3, 4, 5), 0.25)
    assert float(reconstruction_loss(a, a)) == 0.0
    assert float(reconstruction_loss(a, b)) == pytest.approx(0.25)
    with pytest.raises(ShapeError):
        reconstruction_loss(a, b[:, :2])
