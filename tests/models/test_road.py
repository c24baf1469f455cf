import numpy as np
import pytest

from models.errors import ConfigError, ShapeError
from models.road import RoadMemory, UnderCar
from models.speed import SpeedTrack

HEIGHT = 1.65


def _road_y(z: np.ndarray) -> np.ndarray:
    """A road (world y down) that dips by 1 m over about 30 m: grades up to 6.7 %."""
    return np.tanh((z - 40.0) / 15.0)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _drive(
    n: int = 60,
    step_m: float = 1.0,
    mount_pitch_deg: float = 1.0,
    height: float = HEIGHT,
    seen_m: tuple[float, float] = (6.0, 12.0),
):
    """Cameras ``height`` above the road, pitched with its grade plus a mounting pitch, and each
    step's road points ``seen_m`` ahead in its first camera (a camera 1.65 m up sees the road
    from about 6 m), in baseline units."""
    z = 10.0 + step_m * np.arange(n + 1) * (1 + 0.1 * np.sin(np.arange(n + 1) / 5))  # speed varies
    c = np.stack([np.zeros(n + 1), _road_y(z) - height, z], 1)
    grade = np.gradient(_road_y(z), z)
    R = np.array([_rot_x(-np.arctan(g) - np.radians(mount_pitch_deg)) for g in grade])  # nose down a little
    rng = np.random.default_rng(0)
    rotations, directions, lengths, points = [], [], [], []
    for i in range(n):
        d = c[i + 1] - c[i]
        L = float(np.linalg.norm(d))
        rotations.append(R[i].T @ R[i + 1])
        directions.append(R[i].T @ d / L)
        lengths.append(L)
        pz = rng.uniform(z[i] + seen_m[0], z[i] + seen_m[1], 150)
        world = np.stack([rng.uniform(-2, 2, 150), _road_y(pz), pz], 1)
        points.append(((world - c[i]) @ R[i]).T / L)  # camera i, baseline units
    return np.array(rotations), np.array(directions), np.array(lengths), points


def test_the_road_under_the_car_measures_each_step_on_a_changing_grade():
    rotations, directions, true, points = _drive()
    n = len(true)
    plane = true * (1 + 0.1 * np.random.default_rng(1).standard_normal(n))  # the road plane's, 10 % off
    times = 0.1 * np.arange(n) + 0.05
    memory = RoadMemory.empty().extend(
        rotations, directions, plane, times, np.full(n, 0.1), points, np.zeros(n, dtype=bool)
    )
    refined = UnderCar().refine(memory, HEIGHT)
    # a step is measured once a later camera stands over its road: not the last few
    assert refined.refined[: n - 12].all() and not refined.refined[-3:].any()
    err = np.abs(refined.lengths / true - 1)
    assert np.max(err[refined.refined]) < 0.01, err[refined.refined]
    np.testing.assert_array_equal(refined.lengths[~refined.refined], plane[~refined.refined])
    assert np.median(np.abs(plane / true - 1)[refined.refined]) > 0.04  # what it started from


def test_a_narrow_lens_high_up_has_its_far_road_measured_under_the_car():
    """A 60-degree lens 2.3 m up sees no road nearer than about 12 m: its steps keep the road
    12-22 m ahead (``keep_points``, as VO keeps them), and it is measured once driven over."""
    height = 2.3
    rotations, directions, true, points = _drive(n=80, height=height, seen_m=(12.0, 22.0))
    n = len(true)
    plane = true * 1.06  # the road plane's length, 6 % long, as the van's ran
    times = 0.1 * np.arange(n) + 0.05

    def refined(under_car: UnderCar) -> RoadMemory:
        kept = [under_car.keep_points(p, float(L)) for p, L in zip(points, plane, strict=True)]
        memory = RoadMemory.empty().extend(
            rotations, directions, plane, times, np.full(n, 0.1), kept, np.zeros(n, dtype=bool)
        )
        return under_car.refine(memory, height)

    now = refined(UnderCar())
    # every step with a baseline to triangulate its road (this drive slows almost to a stop
    # around step 47), but those the car has not yet driven 22 m past
    baseline = (plane >= UnderCar().min_length_m)[: n - 25]
    assert now.refined[: n - 25][baseline].all() and now.refined.sum() >= 50
    err = np.abs(now.lengths / true - 1)[now.refined]
    assert np.max(err) < 0.01, err
    # kept only to 12 m ahead (before 25 December), no step of this camera is ever measured
    assert not refined(UnderCar(reach_m=12.0)).refined.any()


def test_the_chain_between_the_cameras_is_what_corrects_the_mounting_pitch():
    """Without the chain's rise (dy), a camera pitched 1 degree against the road would read every
    road point 10 m ahead 0.17 m off: the measurement must not depend on the mounting pitch."""
    for pitch in (0.0, 1.0):
        rotations, directions, true, points = _drive(mount_pitch_deg=pitch)
        n = len(true)
        memory = RoadMemory.empty().extend(
            rotations, directions, true * 1.08, np.arange(n) * 0.1, np.full(n, 0.1), points, np.zeros(n, bool)
        )
        out = UnderCar().refine(memory, HEIGHT)
        assert np.max(np.abs(out.lengths / true - 1)[out.refined]) < 0.01, pitch


def test_a_gap_starts_the_memory_afresh_and_prune_keeps_recent_steps():
    rotations, directions, true, points = _drive(n=20)
    times = 0.1 * np.arange(20)
    gaps = np.zeros(20, bool)
    gaps[12] = True
    m = RoadMemory.empty().extend(rotations, directions, true, times, np.full(20, 0.1), points, gaps)
    assert len(m) == 7 and np.allclose(m.times, times[13:])
    assert m.points.shape == (sum(p.shape[1] for p in points[13:]), 3)
    kept = UnderCar(keep_s=0.35).prune(m, last_time=float(times[-1]))
    assert np.allclose(kept.times, times[-4:])
    np.testing.assert_array_equal(kept.step_points(0), m.step_points(3))
    assert len(UnderCar(max_steps=3).prune(m, None)) == 3


def test_memory_and_track_round_trip_and_old_tracks_still_read():
    rotations, directions, true, points = _drive(n=8)
    uc = UnderCar()
    kept = [uc.keep_points(p, float(L)) for p, L in zip(points, true, strict=True)]
    kept[3] = None  # a step whose motion was the net's: no points
    m = RoadMemory.empty().extend(rotations, directions, true, np.arange(8.0), np.full(8, 0.1), kept, np.zeros(8, bool))
    assert m.counts[3] == 0 and all(0 < m.counts[i] <= uc.max_points for i in (0, 1, 2, 4))
    back = RoadMemory.from_bytes(m.to_bytes())
    for a, b in zip(m._arrays(), back._arrays(), strict=True):
        np.testing.assert_array_equal(a, b)
    track = SpeedTrack(1.5, np.array([1.0, 1.1]), np.array([9.0, 9.5]), np.array([1.0, 0.05]), m)
    again = SpeedTrack.from_bytes(track.to_bytes())
    assert again.last_time == 1.5 and np.allclose(again.speeds, [9.0, 9.5]) and len(again.road) == 8
    np.testing.assert_array_equal(again.road.points, m.points)
    bare = SpeedTrack(1.5, np.array([1.0]), np.array([9.0]), np.array([1.0]))
    assert bare.to_bytes() == np.array([1.5, 1.0, 9.0, 1.0], "<f8").tobytes()  # what sessions already hold
    with pytest.raises(ShapeError, match="cut short"):
        SpeedTrack.from_bytes(track.to_bytes()[:20])
    with pytest.raises(ShapeError, match="points do not match"):
        SpeedTrack.from_bytes(track.to_bytes()[:-4])


def test_config_and_shapes_are_checked():
    with pytest.raises(ConfigError):
        UnderCar(along_m=0)
    with pytest.raises(ConfigError):
        UnderCar(max_ratio=1.0)
    with pytest.raises(ShapeError, match="3 steps need"):
        RoadMemory.empty().extend(
            np.zeros((3, 3, 3)), np.zeros((3, 3)), np.ones(3), np.zeros(3), np.zeros(3), [None], np.zeros(3, bool)
        )
    assert UnderCar().keep_points(np.ones((3, 4)), 0.05) is None  # no baseline to triangulate with


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 500, 501])
def test_the_quick_median_is_numpys(n: int) -> None:
    from models.road import _median

    a = np.random.default_rng(n).normal(size=n)
    assert _median(a) == float(np.median(a))
