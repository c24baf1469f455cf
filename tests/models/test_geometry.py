import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from models import geometry as G
from models.errors import ShapeError

finite = st.floats(-10.0, 10.0, allow_nan=False, width=64)
vec3 = arrays(np.float64, 3, elements=finite)
# rotation vectors with angle strictly inside (0, pi) so that log(exp(w)) == w is well defined
rotvec = arrays(np.float64, 3, elements=st.floats(-1.8, 1.8, allow_nan=False)).filter(
    lambda w: 1e-9 < np.linalg.norm(w) < math.pi - 1e-3
)
angles3 = arrays(np.float64, 3, elements=st.floats(-1.5, 1.5, allow_nan=False))


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return G.make_pose(G.so3_exp(rng.normal(size=3)), rng.normal(size=3) * 5)


@given(rotvec)
def test_so3_log_inverts_exp(w):
    np.testing.assert_allclose(G.so3_log(G.so3_exp(w)), w, atol=1e-8)


@given(rotvec)
def test_so3_exp_is_a_rotation(w):
    R = G.so3_exp(w)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert G.rotation_angle(R) == pytest.approx(np.linalg.norm(w), abs=1e-7)


def test_so3_exp_matches_rodrigues_about_z():
    R = G.so3_exp(np.array([0.0, 0.0, 0.3]))
    c, s = math.cos(0.3), math.sin(0.3)
    np.testing.assert_allclose(R, [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)


def test_so3_log_near_pi_recovers_axis():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    for angle in (math.pi - 1e-6, math.pi):
        w = G.so3_log(G.so3_exp(axis * angle))
        assert np.linalg.norm(w) == pytest.approx(angle, abs=1e-5)
        # at exactly pi, +axis and -axis are the same rotation
        np.testing.assert_allclose(G.so3_exp(w), G.so3_exp(axis * angle), atol=1e-6)


@given(st.integers(0, 2**31))
def test_inverse_and_compose(seed):
    rng = np.random.default_rng(seed)
    A, B = random_pose(rng), random_pose(rng)
    np.testing.assert_allclose(G.se3_compose(A, G.se3_inverse(A)), np.eye(4), atol=1e-10)
    np.testing.assert_allclose(G.se3_inverse(A), np.linalg.inv(A), atol=1e-10)
    np.testing.assert_allclose(A @ G.relative_pose(A, B), B, atol=1e-10)


@given(angles3, st.sampled_from(["xyz", "zyx", "yxz", "xzy", "yzx", "zxy"]))
def test_euler_round_trip(a, order):
    R = G.euler_to_matrix(a, order)
    np.testing.assert_allclose(G.matrix_to_euler(R, order), a, atol=1e-9)


def test_euler_xyz_is_rx_ry_rz():
    a, b, c = 0.1, -0.2, 0.3
    Rx = G.so3_exp(np.array([a, 0, 0]))
    Ry = G.so3_exp(np.array([0, b, 0]))
    Rz = G.so3_exp(np.array([0, 0, c]))
    np.testing.assert_allclose(G.euler_to_matrix([a, b, c], "xyz"), Rx @ Ry @ Rz, atol=1e-12)


@given(rotvec)
def test_quaternion_round_trip(w):
    R = G.so3_exp(w)
    q = G.matrix_to_quaternion(R)
    assert q[3] >= 0
    assert np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(G.quaternion_to_matrix(q), R, atol=1e-10)


def test_quaternion_convention_is_xyzw():
    # 90 degrees about z
    q = G.matrix_to_quaternion(G.so3_exp(np.array([0, 0, math.pi / 2])))
    np.testing.assert_allclose(q, [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)], atol=1e-12)


@given(st.integers(0, 2**31), st.integers(1, 4))
@settings(max_examples=30)
def test_trajectory_relative_round_trip(seed, gap):
    rng = np.random.default_rng(seed)
    traj = G.trajectory_from_relative(np.stack([random_pose(rng) for _ in range(8)]), start=random_pose(rng))
    rel1 = G.relative_from_trajectory(traj)
    np.testing.assert_allclose(G.trajectory_from_relative(rel1, start=traj[0]), traj, atol=1e-8)
    relg = G.relative_from_trajectory(traj, gap=gap)
    assert relg.shape == (len(traj) - gap, 4, 4)
    np.testing.assert_allclose(traj[0] @ relg[0], traj[gap], atol=1e-8)


@given(st.integers(0, 2**31), st.booleans())
@settings(max_examples=30)
def test_umeyama_recovers_similarity(seed, with_scale):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(50, 3)) * 10
    R = G.so3_exp(rng.normal(size=3))
    s = float(rng.uniform(0.2, 5.0)) if with_scale else 1.0
    t = rng.normal(size=3) * 20
    dst = s * src @ R.T + t
    R2, t2, s2 = G.umeyama_alignment(src, dst, with_scale=with_scale)
    np.testing.assert_allclose(R2, R, atol=1e-8)
    np.testing.assert_allclose(t2, t, atol=1e-6)
    assert s2 == pytest.approx(s, rel=1e-8)


def test_umeyama_without_scale_does_not_rescale():
    src = np.random.default_rng(0).normal(size=(20, 3))
    _, _, s = G.umeyama_alignment(src, 3.0 * src, with_scale=False)
    assert s == 1.0


def test_pose_vec_round_trip():
    v = np.array([1.0, -2.0, 3.0, 0.1, -0.2, 0.05])
    np.testing.assert_allclose(G.pose_to_vec(G.vec_to_pose(v)), v, atol=1e-12)


def test_shape_errors_say_what_they_got():
    with pytest.raises(ShapeError, match=r"got \(3, 3\)"):
        G.se3_inverse(np.eye(3))
    with pytest.raises(ShapeError, match="needs at least 3"):
        G.umeyama_alignment(np.zeros((2, 3)), np.zeros((2, 3)))


# ------------------------------------------------------------------ torch twins agree with numpy


def test_torch_exp_log_match_numpy():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(64, 3)) * 0.7
    wt = torch.tensor(w)
    np.testing.assert_allclose(G.so3_exp_torch(wt).numpy(), G.so3_exp(w), atol=1e-12)
    R = G.so3_exp(w)
    np.testing.assert_allclose(G.so3_log_torch(torch.tensor(R)).numpy(), G.so3_log(R), atol=1e-6)


def test_torch_exp_gradient_is_finite_at_zero():
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    G.so3_exp_torch(w).sum().backward()
    assert torch.isfinite(w.grad).all()
    # d/dw of R[1,0] at 0 is the hat-matrix derivative: +1 along z
    w2 = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    G.so3_exp_torch(w2)[1, 0].backward()
    np.testing.assert_allclose(w2.grad.numpy(), [0, 0, 1], atol=1e-12)


def test_compose_window_matches_numpy_chain():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(2, 5, 6)) * 0.3
    rel = G.vec_to_pose_torch(torch.tensor(v))
    comp = G.compose_window(rel).numpy()
    for b in range(2):
        chain = G.trajectory_from_relative(G.vec_to_pose(v[b]))[1:]
        np.testing.assert_allclose(comp[b], chain, atol=1e-10)
    np.testing.assert_allclose(G.se3_inverse_torch(rel).numpy(), G.se3_inverse(G.vec_to_pose(v)), atol=1e-12)
