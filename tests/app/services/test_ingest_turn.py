"""The turn estimate an upload batch makes for a session that declares none (TurnEstimate)."""

from __future__ import annotations

import numpy as np
import pytest

from app.services.ingest import TurnEstimate
from models.views import mount_rotation


def _drive(frames: int, yaw_deg: float, pitch_deg: float = 0.0, step_m: float = 1.0) -> np.ndarray:
    """A car driving straight down z, its camera turned on it by yaw and pitch."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = np.arange(frames) * step_m
    turned = mount_rotation(yaw_deg, pitch_deg)
    if turned is not None:
        poses[:, :3, :3] = turned
    return poses


def test_the_estimate_waits_for_enough_pairs_counting_the_sessions_earlier_frames() -> None:
    poses = _drive(30, 5.0, -2.0)
    alone = TurnEstimate(np.zeros((0, 3, 4)), min_pairs=25)
    assert alone(poses[:20]) is None and not alone.settled  # 19 pairs
    joined = TurnEstimate(poses[:20, :3, :], min_pairs=25)  # the session's frames so far, then the batch
    rotation = joined(poses[19:])
    assert joined.settled and joined.pairs == 29
    assert joined.yaw_deg == pytest.approx(5.0, abs=1e-6) and joined.pitch_deg == pytest.approx(-2.0, abs=1e-6)
    np.testing.assert_allclose(rotation, mount_rotation(5.0, -2.0), atol=1e-9)


def test_a_camera_that_does_not_look_ahead_is_left_as_it_is() -> None:
    """A side camera (40 degrees) is past what a road camera's turn may be: nothing is recorded,
    and its frames stay as taken, as an undeclared turn's did before the estimate."""
    side = TurnEstimate(np.zeros((0, 3, 4)), min_pairs=10)
    assert side(_drive(20, 40.0)) is None and not side.settled
