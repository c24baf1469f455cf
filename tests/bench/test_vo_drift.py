"""bench.vo_drift's arithmetic on drives whose errors are known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from bench.vo_drift import ablations, ate, step_errors
from models.geometry import make_pose, so3_exp, trajectory_from_relative


def _drive(n: int = 300, seed: int = 0) -> np.ndarray:
    """True steps of a car: about 1 m forward, a gentle weave in yaw, a little pitch."""
    rng = np.random.default_rng(seed)
    steps = []
    for i in range(n):
        yaw = 0.01 * np.sin(i / 25.0) + 0.002 * rng.standard_normal()
        pitch = 0.001 * rng.standard_normal()
        steps.append(make_pose(so3_exp(np.array([pitch, yaw, 0.0])), np.array([0.0, 0.0, 1.0 + 0.05 * np.sin(i / 40)])))
    return np.stack(steps)


def test_a_constant_yaw_bias_is_reported_and_taken_out() -> None:
    true_rel = _drive()
    bias = np.radians(0.01)  # 10 mdeg a step
    rel = np.stack([T @ make_pose(so3_exp(np.array([0.0, bias, 0.0])), np.zeros(3)) for T in true_rel])
    gt = trajectory_from_relative(true_rel)
    err = step_errors(rel, true_rel)
    assert np.degrees(err["rotation"][:, 1]).mean() * 1000 == pytest.approx(10.0, rel=1e-6)
    assert np.allclose(err["rotation"][:, [0, 2]], 0.0, atol=1e-12)
    assert np.allclose(err["length"], 0.0, atol=1e-12)
    out = ablations(rel, true_rel, gt, err["rotation"])
    assert out["as estimated"] > 0.3  # 3 degrees of heading over 300 m, after the rigid alignment
    assert out["rotation from the truth"] == pytest.approx(0.0, abs=1e-9)
    assert out["yaw from the truth (pitch and roll errors kept)"] == pytest.approx(0.0, abs=1e-9)
    assert out["pitch and roll from the truth (yaw error kept)"] == pytest.approx(out["as estimated"], rel=1e-9)
    assert out["the mean rotation error (bias) taken out"] == pytest.approx(0.0, abs=1e-6)


def test_length_and_direction_errors_land_in_their_own_rows() -> None:
    true_rel = _drive(seed=1)
    gt = trajectory_from_relative(true_rel)
    long = true_rel.copy()
    long[:, :3, 3] *= 1.05  # every step 5 % long: only the length row removes it
    err = step_errors(long, true_rel)
    assert np.allclose(err["length"], 0.05)
    out = ablations(long, true_rel, gt, err["rotation"])
    assert out["as estimated"] > 0.5
    assert out["step length from the truth"] == pytest.approx(0.0, abs=1e-9)
    assert out["translation direction from the truth"] == pytest.approx(out["as estimated"], rel=1e-9)
    assert ate(true_rel, gt) == pytest.approx(0.0, abs=1e-9)
