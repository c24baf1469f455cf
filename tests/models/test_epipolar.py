import numpy as np
import pytest

from models import geometry as G
from models.data.kitti import KITTI_00_INTRINSICS
from models.epipolar import (
    consistent_points,
    essential_from_flow,
    front_share,
    ground_scale,
    motion_from_essential,
    moving_points,
    plane_scale,
    plane_scales,
    refine_essential,
    road_mask,
    sampson_distances,
    select_road,
    settled_scale,
)
from tests.utils.scenes import analytic_flow, street_depth

INTR = KITTI_00_INTRINSICS.scaled(416, 128)


def test_essential_from_analytic_flow_recovers_the_motion():
    depth = street_depth(416, 128, INTR)
    v = np.array([0.05, -0.01, 1.0, 0.001, 0.02, -0.002])
    T = G.vec_to_pose(v)
    flow = analytic_flow(depth, INTR, T)
    R, t_dir, share = essential_from_flow(flow, INTR)
    assert share > 0.9
    assert np.degrees(G.rotation_angle(R.T @ T[:3, :3])) < 0.01
    np.testing.assert_allclose(t_dir, v[:3] / np.linalg.norm(v[:3]), atol=2e-3)


@pytest.mark.parametrize("height", [1.65, 2.2])
def test_ground_scale_recovers_the_metric_step_from_the_camera_height(height):
    depth = street_depth(416, 128, INTR, camera_height=height)
    v = np.array([0.03, -0.005, 0.9, 0.002, 0.015, -0.001])  # 0.9 m forward, turning
    T = G.vec_to_pose(v)
    p1, p2 = consistent_points(analytic_flow(depth, INTR, T), None, step=4)
    t_unit = v[:3] / np.linalg.norm(v[:3])
    # the net's guess of the speed only selects the road points: 20% off must not matter
    for prior in (0.75, 0.9, 1.1):
        scale = ground_scale(p1, p2, INTR, T[:3, :3], t_unit, prior, height)
        assert scale == pytest.approx(np.linalg.norm(v[:3]), rel=0.01)
    # the wrong height gives the scale in proportion: it is the only metric cue
    wrong = ground_scale(p1, p2, INTR, T[:3, :3], t_unit, 0.9, 1.3 * height)
    assert wrong == pytest.approx(1.3 * np.linalg.norm(v[:3]), rel=0.02)


def test_ground_scale_declines_without_a_road():
    depth = np.full((128, 416), 15.0)  # a wall ahead, no road below
    v = np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])
    T = G.vec_to_pose(v)
    p1, p2 = consistent_points(analytic_flow(depth, INTR, T), None, step=4)
    assert ground_scale(p1, p2, INTR, T[:3, :3], np.array([0.0, 0.0, 1.0]), 1.0, 1.65) is None


def _road_beside_parked_cars(rng: np.random.Generator) -> np.ndarray:
    """Triangulated points (3, N) of a step 1 m long, in metres (= baseline units): the road
    1.65 m below the camera, and the lower bodies of cars parked 1.5-3 m to the left, 0.1-0.5 m
    above it."""
    n_road, n_car = 600, 150
    road = np.stack([rng.uniform(-6, 6, n_road), 1.65 + rng.normal(0, 0.02, n_road), rng.uniform(3, 25, n_road)])
    car = np.stack([rng.uniform(-3, -1.5, n_car), 1.65 - rng.uniform(0.1, 0.5, n_car), rng.uniform(4, 15, n_car)])
    return np.concatenate([road, car], 1)


def test_a_long_prior_picks_the_cars_and_settling_finds_the_road_again():
    X = _road_beside_parked_cars(np.random.default_rng(3))
    # the net's speed 40 % long: at that scale the road lands below the band, the cars in it,
    # and the plane through the cars confirms a step too long
    once = plane_scale(select_road(X, 1.4, 1.65), 1.65)
    assert once is not None and once > 1.05
    scale, road = settled_scale(X, 1.4, 1.65)
    assert scale == pytest.approx(1.0, abs=0.01)
    assert np.median(road[1]) == pytest.approx(1.65, abs=0.03)  # the points it kept are the road's


def test_settling_leaves_a_clean_road_where_it_was():
    rng = np.random.default_rng(4)
    X = _road_beside_parked_cars(rng)[:, :600] / 0.8  # the road alone, a step 0.8 m long
    for prior in (0.7, 0.8, 0.95):
        scale, _ = settled_scale(X, prior, 1.65)
        assert scale == pytest.approx(0.8, rel=0.005)


def test_no_rounds_is_the_road_picked_once_at_the_prior():
    """``VisualOdometry(settle_road=0)`` and the benchmarks' "picked once" rows rely on this."""
    X = _road_beside_parked_cars(np.random.default_rng(3))
    for prior in (0.8, 1.0, 1.4):
        scale, road = settled_scale(X, prior, 1.65, rounds=0)
        assert scale == plane_scale(select_road(X, prior, 1.65), 1.65)
        np.testing.assert_array_equal(road, select_road(X, prior, 1.65))
    assert settled_scale(X, 1.4, 1.65, rounds=0)[0] != pytest.approx(settled_scale(X, 1.4, 1.65)[0], abs=0.01)


def test_a_first_pick_that_settling_confirms_stands_with_its_own_points():
    """Settling only overrides a first pick it moves by more than ``keep_within``: a clean road
    at a near prior keeps the narrow band's answer exactly, while the cars' pick is overridden."""
    rng = np.random.default_rng(7)
    scatter = rng.normal(0, 0.4, (3, 60)) + np.array([[0.0], [1.65], [10.0]])  # badly triangulated points near the road
    X = np.concatenate([_road_beside_parked_cars(rng)[:, :600], scatter], 1)
    first = plane_scale(select_road(X, 1.0, 1.65), 1.65)
    wide, _ = settled_scale(X, 1.0, 1.65, keep_within=0.0)
    assert first is not None and wide is not None and first != wide  # the bands' fits differ ...
    assert abs(wide - first) < 0.05 * first  # ... by less than the check's margin
    scale, road = settled_scale(X, 1.0, 1.65)
    assert scale == first
    np.testing.assert_array_equal(road, select_road(X, 1.0, 1.65))
    cars = _road_beside_parked_cars(np.random.default_rng(3))
    assert settled_scale(cars, 1.4, 1.65)[0] == settled_scale(cars, 1.4, 1.65, keep_within=0.0)[0]


def test_settling_finds_no_scale_without_a_road():
    rng = np.random.default_rng(5)
    wall = np.stack([rng.uniform(-3, 3, 400), rng.uniform(-2, 2, 400), np.full(400, 12.0)])  # a wall ahead
    scale, _ = settled_scale(wall, 1.0, 1.65)
    assert scale is None


def test_refine_essential_converges_from_a_perturbed_start():
    depth = street_depth(416, 128, INTR)
    v = np.array([0.04, -0.01, 1.0, 0.002, 0.03, -0.001])
    T = G.vec_to_pose(v)
    p1, p2 = consistent_points(analytic_flow(depth, INTR, T), None, step=4)
    start = v + np.array([0.1, 0.05, 0.0, 0.004, -0.006, 0.003])  # 0.4 deg and 6 deg of direction off
    R, t_dir, share = refine_essential(p1, p2, INTR, start)
    assert share > 0.95
    assert np.degrees(G.rotation_angle(R.T @ T[:3, :3])) < 0.005
    np.testing.assert_allclose(t_dir, v[:3] / np.linalg.norm(v[:3]), atol=1e-3)
    assert refine_essential(p1[:, :10], p2[:, :10], INTR, start) is None  # too few points


@pytest.mark.parametrize("speed", [1.0, 0.1])
def test_refine_essential_takes_the_sign_of_the_translation_from_the_points_not_the_start(speed):
    # the Sampson distance cannot tell t from -t: a start pointing backwards (a net fooled by
    # the traffic) must not drive the camera backwards
    depth = street_depth(416, 128, INTR)
    v = np.array([0.04 * speed, -0.01 * speed, speed, 0.002, 0.03, -0.001])
    T = G.vec_to_pose(v)
    p1, p2 = consistent_points(analytic_flow(depth, INTR, T), None, step=4)
    forward = v[:3] / np.linalg.norm(v[:3])
    backwards = np.concatenate([-v[:3], v[3:]])
    for start in (v, backwards):
        _, t_dir, _ = refine_essential(p1, p2, INTR, start)
        np.testing.assert_allclose(t_dir, forward, atol=1e-3)
    assert front_share(p1, p2, INTR, T[:3, :3], forward) > 0.99
    assert front_share(p1, p2, INTR, T[:3, :3], -forward) < 0.01
    # no parallax (a camera that only turns): no point decides
    assert front_share(p1, p1, INTR, np.eye(3), forward) == 0.5


@pytest.mark.parametrize(
    "v",
    [
        [0.04, -0.01, 1.0, 0.002, 0.03, -0.001],  # ahead, turning
        [-1.3, 0.02, 0.4, 0.001, -0.05, 0.002],  # mostly sideways: a query from the next lane
        [0.02, 0.0, -0.8, -0.003, 0.01, 0.0],  # backwards
    ],
)
def test_the_motion_of_an_essential_matrix_is_the_decomposition_that_puts_the_points_in_front(v):
    import cv2

    v = np.asarray(v)
    T = G.vec_to_pose(v)
    depth = street_depth(416, 128, INTR)
    p1, p2 = consistent_points(analytic_flow(depth, INTR, T), None, step=8)
    # E of x2 = R21 x1 + t21 (OpenCV's convention), in either of its signs
    R21, t21 = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
    E = G.hat(t21 / np.linalg.norm(t21)) @ R21
    for e in (E, -E):
        R, t_dir, front = motion_from_essential(e, p1, p2, INTR)
        assert np.degrees(G.rotation_angle(R.T @ T[:3, :3])) < 1e-6
        np.testing.assert_allclose(t_dir, v[:3] / np.linalg.norm(v[:3]), atol=1e-9)
        assert front.mean() > 0.9  # the rest, near the epipole, too near parallel to say
        _, R_cv, t_cv, _ = cv2.recoverPose(e, p1.T.copy(), p2.T.copy(), INTR.K)
        np.testing.assert_allclose(R, R_cv.T, atol=1e-9)  # OpenCV's choice, as T_1_2
        np.testing.assert_allclose(t_dir, -R_cv.T @ t_cv.ravel(), atol=1e-9)


def _plane_scale_reference(P: np.ndarray, camera_height_m: float, min_points: int = 15, max_tilt: float = 0.25):
    """The road plane's fit one choice at a time, as it was written before plane_scales: least
    squares by SVD, numpy's median."""
    if P.shape[1] < min_points:
        return None
    A = np.stack([P[0], P[2], np.ones(P.shape[1])], 1)
    w = np.ones(P.shape[1])
    for _ in range(5):
        coef = np.linalg.lstsq(A * w[:, None], P[1] * w, rcond=None)[0]
        r = P[1] - A @ coef
        s = 1.4826 * float(np.median(np.abs(r))) + 1e-12
        w = 1.0 / (1.0 + (r / (2.0 * s)) ** 2)
    a, b, h = coef
    if abs(a) > max_tilt or abs(b) > max_tilt:
        return None
    units = h / np.sqrt(1.0 + a * a + b * b)
    return float(camera_height_m / units) if units > 0 else None


def test_the_planes_of_many_bands_at_once_are_the_planes_fitted_one_at_a_time():
    """The loops' scale fits 25 bands of one pair together (plane_scales). A road 1.65 m below
    a camera at a step of 1.3 m, cars' lower bodies 0.4 m above it, a wall beside it, and NaN
    where triangulation failed: every band's scale, or its absence, is the one-at-a-time fit's."""
    rng = np.random.default_rng(5)
    step, height = 1.3, 1.65
    road = np.stack([rng.uniform(-5, 5, 600), height + rng.normal(0, 0.02, 600), rng.uniform(3, 24, 600)])
    cars = np.stack([rng.uniform(2, 4, 150), height - 0.4 + rng.normal(0, 0.05, 150), rng.uniform(5, 20, 150)])
    wall = np.stack([np.full(100, -5.5), rng.uniform(0.5, 2.5, 100), rng.uniform(4, 20, 100)])
    X = np.concatenate([road, cars, wall, np.full((3, 20), np.nan)], axis=1) / step
    priors = np.geomspace(0.1, 10.0, 25)
    masks = np.stack([road_mask(X, float(p), height) for p in priors])
    masks[3] = False
    masks[3, :10] = True  # too few points
    batched = plane_scales(X, masks, height)
    for k, mask in enumerate(masks):
        expected = _plane_scale_reference(X[:, mask], height)
        if expected is None:
            assert np.isnan(batched[k]), k
        else:
            assert batched[k] == pytest.approx(expected, rel=1e-9), k
        assert plane_scale(X[:, mask], height) == (None if expected is None else pytest.approx(expected, rel=1e-9))
    assert np.isfinite(batched).sum() >= 3  # bands near the true step find the road
    near = np.argmin(np.abs(priors - step))
    assert batched[near] == pytest.approx(step, rel=0.02)


def test_a_degenerate_band_has_no_plane_and_breaks_no_other():
    """Points on one line across the road (every z the same) give no plane; the fit of the
    other band, solved in the same call, still stands."""
    rng = np.random.default_rng(6)
    good = np.stack([rng.uniform(-4, 4, 200), np.full(200, 1.65), rng.uniform(4, 20, 200)])
    line = np.stack([rng.uniform(-4, 4, 40), np.full(40, 1.65), np.full(40, 8.0)])
    X = np.concatenate([good, line], axis=1)
    masks = np.zeros((2, X.shape[1]), dtype=bool)
    masks[0, :200] = True
    masks[1, 200:] = True
    out = plane_scales(X, masks, 1.65)
    assert out[0] == pytest.approx(1.0, rel=1e-6)
    assert out[1] == pytest.approx(_plane_scale_reference(X[:, 200:], 1.65) or np.nan, rel=1e-6, nan_ok=True)


def _street_with_traffic(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The street's flow under the motion T (T_1_2) with two cars in it, and the cars' pixels:
    one 12 m ahead on the left crossing the street (1.2 m to the right between the frames), one
    14 m ahead on the right driving away at twice the camera's speed."""
    depth = street_depth(416, 128, INTR)
    flow = analytic_flow(depth, INTR, T)
    moving = np.zeros(depth.shape, bool)
    T_2_1 = G.se3_inverse(T)
    for (c0, c1), z, shift in [((120, 190), 12.0, [1.2, 0.0, 0.0]), ((250, 330), 14.0, 2.0 * T[:3, 3])]:
        box = (slice(40, 75), slice(c0, c1))
        car_depth = np.full(depth.shape, z)
        # the car's points move by ``shift`` (camera-1 axes) between the frames: as seen from
        # camera 2, they are static points under the motion X2 = R (X1 + shift) + t
        seen = T_2_1.copy()
        seen[:3, 3] = T_2_1[:3, :3] @ np.asarray(shift) + T_2_1[:3, 3]
        car_flow = analytic_flow(car_depth, INTR, G.se3_inverse(seen))
        flow[:, box[0], box[1]] = car_flow[:, box[0], box[1]]
        moving[box] = True
    return flow, moving


def test_the_motion_fields_residual_finds_the_cars_no_static_point_could_be():
    v = np.array([0.03, -0.01, 1.0, 0.002, 0.02, -0.001])
    T = G.vec_to_pose(v)
    flow, moving = _street_with_traffic(T)
    p1, p2 = consistent_points(flow, None, step=4)
    on_car = moving[p1[1].astype(int), p1[0].astype(int)]
    t_unit = T[:3, 3] / np.linalg.norm(T[:3, 3])
    sampson = sampson_distances(p1, p2, INTR, T[:3, :3], t_unit)
    # against the fundamental matrix's own Sampson distance, in pixels
    x1, x2 = np.vstack([p1, np.ones(p1.shape[1])]), np.vstack([p2, np.ones(p2.shape[1])])
    Ki = np.linalg.inv(INTR.K)
    F = Ki.T @ G.hat(t_unit) @ T[:3, :3] @ Ki
    Fx2, Ftx1 = F @ x2, F.T @ x1
    reference = np.einsum("in,in->n", x1, Fx2) / np.sqrt(Fx2[0] ** 2 + Fx2[1] ** 2 + Ftx1[0] ** 2 + Ftx1[1] ** 2)
    np.testing.assert_allclose(sampson, reference, rtol=0.02, atol=1e-6)  # fx and fy differ by under 1 %
    flagged = moving_points(p1, p2, INTR, T[:3, :3], t_unit, sampson)
    assert flagged[on_car].mean() > 0.9  # the crossing car off its epipolar lines, the other behind
    assert flagged[~on_car].mean() < 0.005
    # the points, not the fit's start, say which way the camera went
    np.testing.assert_array_equal(moving_points(p1, p2, INTR, T[:3, :3], -t_unit, sampson), flagged)


def test_rejecting_the_moving_points_takes_the_traffic_out_of_the_fit():
    v = np.array([0.03, -0.01, 1.0, 0.002, 0.02, -0.001])
    T = G.vec_to_pose(v)
    flow, _ = _street_with_traffic(T)
    p1, p2 = consistent_points(flow, None, step=4)
    start = v + np.array([0.05, 0.02, 0.0, 0.002, -0.003, 0.001])
    errors = {}
    for reject in (False, True):
        R, t_dir, _ = refine_essential(p1, p2, INTR, start, reject_moving=reject)
        errors[reject] = (
            np.degrees(G.rotation_angle(R.T @ T[:3, :3])),
            np.degrees(np.arccos(np.clip(t_dir @ v[:3] / np.linalg.norm(v[:3]), -1, 1))),
        )
    assert errors[True][0] < 0.002 and errors[True][1] < 0.02
    assert errors[True][0] < errors[False][0] and errors[True][1] < errors[False][1]
