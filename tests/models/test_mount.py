"""A camera's turn on its car, read from the poses of its drive (models.mount)."""

from __future__ import annotations

import numpy as np
import pytest

from models.data.kitti import read_kitti_poses
from models.errors import ShapeError
from models.mount import Heading, heading_of_motion, mount_from_heading
from models.views import MAX_MOUNT_TURN_DEG, mount_rotation
from tests.utils.paths import require_kitti00


def _turned(poses: np.ndarray, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """The poses of a camera turned on the car whose camera ``poses`` are (R_world_car R_car_camera)."""
    out = np.array(poses, dtype=np.float64)
    r = mount_rotation(yaw_deg, pitch_deg)
    if r is not None:
        out[:, :3, :3] = out[:, :3, :3] @ r
    return out


def _arc(frames: int, yaw_rate_deg: float, step_m: float, heading_deg: float = 0.0) -> np.ndarray:
    """A car on a flat circle (camera y down), turning ``yaw_rate_deg`` a frame, its camera looking
    along its heading turned ``heading_deg`` to the right."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    theta, x, z = 0.0, 0.0, 0.0
    for k in range(frames):
        a = np.radians(theta)
        poses[k, :3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        poses[k, :3, 3] = (x, 0.0, z)
        # the next position: along the chord of the arc, half-way between the two headings
        mid = np.radians(theta + yaw_rate_deg / 2)
        x, z = x + step_m * np.sin(mid), z + step_m * np.cos(mid)
        theta += yaw_rate_deg
    return _turned(poses, heading_deg, 0.0)


def _procedural_car(frames: int = 600, seed: int = 3) -> np.ndarray:
    from models.data.synth.generate import route_poses

    return route_poses(None, frames, seed)[0]


def test_the_training_drives_camera_looks_along_its_motion() -> None:
    """The encoder's training drives (procedural routes) are what a camera is turned back to."""
    for seed in (1, 3, 11):
        heading = heading_of_motion(_procedural_car(seed=seed))
        assert heading is not None and heading.pairs > 400
        assert abs(heading.yaw_deg) < 0.05 and abs(heading.pitch_deg) < 0.05
        yaw, pitch = mount_from_heading(heading)
        assert abs(yaw) < 0.05 and abs(pitch) < 0.05


def test_kittis_camera_is_pitched_a_degree_down_on_its_car() -> None:
    heading = heading_of_motion(read_kitti_poses(require_kitti00() / "KITTI_00_gt.txt"))
    assert heading is not None and heading.pairs > 3000
    yaw, pitch = mount_from_heading(heading)
    assert yaw == pytest.approx(-0.05, abs=0.05)
    assert pitch == pytest.approx(-1.02, abs=0.05)


@pytest.mark.parametrize(("yaw", "pitch"), [(4.0, -3.0), (-3.0, 2.0), (10.0, 5.0), (-12.0, -6.0), (0.0, 0.0)])
def test_a_camera_turned_on_its_car_reads_back_its_turn(yaw: float, pitch: float) -> None:
    heading = heading_of_motion(_turned(_procedural_car(), yaw, pitch))
    assert heading is not None
    est_yaw, est_pitch = mount_from_heading(heading)
    assert est_yaw == pytest.approx(yaw, abs=0.05)
    assert est_pitch == pytest.approx(pitch, abs=0.05)


def test_turning_back_by_the_estimate_puts_the_motion_straight_ahead() -> None:
    for yaw, pitch in [(7.0, -4.0), (-2.0, 9.0), (25.0, 1.0)]:
        d = np.radians([yaw, pitch])
        direction = np.array([np.sin(d[0]) * np.cos(d[1]), -np.sin(d[1]), np.cos(d[0]) * np.cos(d[1])])
        rotation = mount_rotation(*mount_from_heading(Heading(yaw, pitch, 1)))
        assert rotation is not None
        np.testing.assert_allclose(rotation @ direction, [0.0, 0.0, 1.0], atol=1e-9)


def test_a_turn_past_the_limit_is_clipped() -> None:
    yaw, pitch = mount_from_heading((-60.0, 0.0))
    assert yaw == MAX_MOUNT_TURN_DEG and pitch == pytest.approx(0.0, abs=1e-9)


def test_a_curve_is_read_along_its_heading_not_its_chord() -> None:
    # 0.8 degrees a frame: each chord points 0.4 degrees inside the heading
    heading = heading_of_motion(_arc(200, 0.8, 1.0, heading_deg=-2.0))
    assert heading is not None and heading.pairs == 199
    assert heading.yaw_deg == pytest.approx(2.0, abs=1e-6)  # the camera turned left sees its motion to the right
    assert heading.pitch_deg == pytest.approx(0.0, abs=1e-6)


def test_sharp_turns_a_stopped_car_and_reversing_are_left_out() -> None:
    straight = _arc(50, 0.0, 1.0, heading_deg=3.0)
    # a car standing still, its VO translation noise pointing anywhere
    stopped = np.tile(straight[-1], (20, 1, 1))
    rng = np.random.default_rng(0)
    stopped[:, :3, 3] += rng.normal(0.0, 0.02, (20, 3))
    sharp = _arc(30, 5.0, 1.0)
    sharp[:, :3, 3] += stopped[-1, :3, 3] - sharp[0, :3, 3]
    # and the car backing out the way it came
    back = straight[::-1].copy()
    back[:, :3, 3] += sharp[-1, :3, 3] - back[0, :3, 3]
    heading = heading_of_motion(np.concatenate([straight, stopped, sharp, back]))
    assert heading is not None and heading.pairs == 49
    assert heading.yaw_deg == pytest.approx(-3.0, abs=1e-6)
    assert heading_of_motion(stopped) is None
    assert heading_of_motion(straight[:1]) is None


def test_poses_of_the_wrong_shape_are_refused() -> None:
    with pytest.raises(ShapeError, match=r"\(N, 4, 4\) or \(N, 3, 4\)"):
        heading_of_motion(np.zeros((5, 3, 3)))
