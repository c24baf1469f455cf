import math

import gtsam
import numpy as np
import pytest

from models import geometry as G
from models.errors import ConfigError, ShapeError
from models.posegraph import (
    GraphEdge,
    IncrementalPoseGraph,
    PoseGraphConfig,
    PoseGraphResult,
    _metric_between_sim3,
    odometry_sigmas,
    optimise_pose_graph,
)

# A loop measurement as good as one VO step: 5 cm, 0.06 deg.
LOOP_SIGMAS = np.array([1e-3] * 3 + [0.05] * 3)
# VO's systematic heading error: 3e-4 rad (0.017 deg) per 2 m edge, within the 1e-3 rad it claims.
YAW_BIAS_RAD = 3e-4


def rectangle_drive(side_steps: int = 45, turn_steps: int = 5, step_m: float = 2.0) -> np.ndarray:
    """200 keyframes, 2 m apart, around a 100 m x 100 m block with rounded corners.

    KITTI convention: the car drives along the camera's +z and turns about its y axis, so
    the drive lies in the x-z plane. The pose after the last step would be the first again.
    """
    straight = G.make_pose(np.eye(3), [0.0, 0.0, step_m])
    turn = G.make_pose(G.so3_exp(np.array([0.0, math.radians(90 / turn_steps), 0.0])), [0.0, 0.0, step_m])
    rel = ([straight] * side_steps + [turn] * turn_steps) * 4
    return G.trajectory_from_relative(np.stack(rel))[:-1]


def vo_measurements(
    truth: np.ndarray, seed: int, *, yaw_bias_rad: float = YAW_BIAS_RAD, scale_end: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """What VO reports between consecutive keyframes, and the sigmas it claims.

    The error is noise at half the claimed sigmas, a yaw bias (so the drive drifts by metres,
    not centimetres) and, for a monocular VO, translations scaled by a factor that grows
    linearly from 1 to ``scale_end`` along the drive.
    """
    rng = np.random.default_rng(seed)
    rel = G.relative_from_trajectory(truth)
    meas, sigmas = [], []
    for k, T in enumerate(rel):
        s = odometry_sigmas(float(np.linalg.norm(T[:3, 3])), float(G.rotation_angle(T[:3, :3])))
        noise = G.make_pose(
            G.so3_exp(rng.normal(0.0, s[:3] / 2) + np.array([0.0, yaw_bias_rad, 0.0])), rng.normal(0.0, s[3:] / 2)
        )
        M = T @ noise
        M[:3, 3] *= 1.0 + (scale_end - 1.0) * k / (len(rel) - 1)
        meas.append(M)
        sigmas.append(s)
    return np.stack(meas), np.stack(sigmas)


def odometry_graph(
    meas: np.ndarray, sigmas: np.ndarray, start: np.ndarray, first_id: int = 0
) -> tuple[dict[int, np.ndarray], list[GraphEdge]]:
    """Dead-reckoned initial poses and the odometry edges of one session."""
    dead_reckoned = G.trajectory_from_relative(meas, start)
    initial = {first_id + i: T for i, T in enumerate(dead_reckoned)}
    edges = [
        GraphEdge("odometry", first_id + k, first_id + k + 1, M, s)
        for k, (M, s) in enumerate(zip(meas, sigmas, strict=True))
    ]
    return initial, edges


def position_rmse(poses: dict[int, np.ndarray], truth: np.ndarray, first_id: int = 0) -> float:
    est = np.stack([poses[first_id + i][:3, 3] for i in range(len(truth))])
    return float(np.sqrt(np.mean(np.sum((est - truth[:, :3, 3]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def drive() -> dict:
    truth = rectangle_drive()
    n = len(truth)
    meas, sigmas = vo_measurements(truth, seed=0)
    initial, odometry = odometry_graph(meas, sigmas, truth[0])
    true_loop = GraphEdge("loop", n - 1, 0, G.relative_pose(truth[-1], truth[0]), LOOP_SIGMAS)
    # nodes 50 and 150 are on opposite sides of the block, 100 m apart; this claims 5 m
    false_loop = GraphEdge(
        "loop", 50, 150, G.make_pose(G.so3_exp(np.array([0.0, 0.3, 0.0])), [1.0, 0.0, 5.0]), LOOP_SIGMAS
    )
    return {"truth": truth, "initial": initial, "odometry": odometry, "true_loop": true_loop, "false_loop": false_loop}


@pytest.fixture(scope="module")
def one_true_loop(drive: dict) -> PoseGraphResult:
    edges = [*drive["odometry"], drive["true_loop"]]
    return optimise_pose_graph(drive["initial"], edges, [0], PoseGraphConfig(robust_kernel="none"))


# --------------------------------------------------------------------------- loop closure


@pytest.mark.parametrize("kernel", ["cauchy", "huber", "gnc", "none"])
def test_one_true_loop_removes_the_drift(drive: dict, kernel: str) -> None:
    edges = [*drive["odometry"], drive["true_loop"]]
    result = optimise_pose_graph(drive["initial"], edges, [0], PoseGraphConfig(robust_kernel=kernel))
    before = position_rmse(drive["initial"], drive["truth"])
    after = position_rmse(result.poses, drive["truth"])
    assert before > 3.0  # the dead-reckoned drive has drifted by metres
    # a Cauchy solved once at its final width stalls here with the loop ignored (after ≈ 3.1 m)
    assert after < 0.25 * before and after < 0.75
    assert result.outlier_edges == []
    assert result.edge_chi2[-1] < PoseGraphConfig().outlier_chi2
    assert len(result.edge_chi2) == len(edges)
    if kernel != "cauchy":
        # with robust_k = 1 on a 6-D residual, Cauchy's own cost is lower with the loop
        # dropped (4.9) than kept (7.9): the graduated solve keeps it regardless
        assert result.final_error < result.initial_error
    assert result.iterations > 0 and result.seconds > 0
    assert set(result.scales.values()) == {1.0}


@pytest.mark.parametrize("kernel", ["cauchy", "gnc"])
def test_robust_kernel_rejects_a_false_loop(drive: dict, one_true_loop: PoseGraphResult, kernel: str) -> None:
    edges = [*drive["odometry"], drive["true_loop"], drive["false_loop"]]
    true_index, false_index = len(edges) - 2, len(edges) - 1
    robust = optimise_pose_graph(drive["initial"], edges, [0], PoseGraphConfig(robust_kernel=kernel))
    plain = optimise_pose_graph(drive["initial"], edges, [0], PoseGraphConfig(robust_kernel="none"))
    reference = position_rmse(one_true_loop.poses, drive["truth"])
    robust_rmse = position_rmse(robust.poses, drive["truth"])
    plain_rmse = position_rmse(plain.poses, drive["truth"])
    # the map is as good as if the false loop had never been proposed...
    assert robust_rmse < reference + 0.05
    assert robust.outlier_edges == [false_index]
    assert robust.edge_chi2[true_index] < PoseGraphConfig().outlier_chi2
    # ...and least squares, which has to believe it, folds the block in on itself
    assert plain_rmse > 10.0 * robust_rmse and plain_rmse > 10.0


@pytest.mark.parametrize("kernel", ["cauchy", "huber", "gnc"])
def test_odometry_stays_gaussian_under_every_kernel(drive: dict, kernel: str) -> None:
    """A VO glitch that the skip edges contradict (chi2 about 20) is still trusted, not rejected."""
    truth, initial, odometry = drive["truth"], drive["initial"], drive["odometry"]
    skips = [
        GraphEdge("odometry", k, k + 2, G.relative_pose(truth[k], truth[k + 2]), odometry_sigmas(4.0, 0.0))
        for k in range(len(truth) - 2)
    ]
    bad = odometry[100]
    glitch = GraphEdge("odometry", 100, 101, bad.T_source_target @ G.make_pose(np.eye(3), [0.5, 0.0, 0.3]), bad.sigmas)
    edges = [*odometry[:100], glitch, *odometry[101:], *skips]
    least_squares = optimise_pose_graph(initial, edges, [0], PoseGraphConfig(robust_kernel="none"))
    assert least_squares.edge_chi2[100] > PoseGraphConfig().outlier_chi2
    result = optimise_pose_graph(initial, edges, [0], PoseGraphConfig(robust_kernel=kernel))
    for key, T in least_squares.poses.items():
        np.testing.assert_allclose(result.poses[key][:3, 3], T[:3, 3], atol=1e-3)
    assert result.outlier_edges == []  # only loop and inter-session edges are ever reported


# --------------------------------------------------------------------------- gauge


def test_anchor_stays_where_it_was(drive: dict) -> None:
    edges = [*drive["odometry"], drive["true_loop"]]
    anchor = 120  # a drifted keyframe: the map is corrected around it, not around node 0
    result = optimise_pose_graph(drive["initial"], edges, [anchor])
    np.testing.assert_allclose(result.poses[anchor], drive["initial"][anchor], atol=1e-6)
    moved = max(np.linalg.norm(result.poses[i][:3, 3] - drive["initial"][i][:3, 3]) for i in drive["initial"])
    assert moved > 1.0


def test_two_disconnected_sessions_each_with_its_anchor(drive: dict) -> None:
    truth_b = rectangle_drive(side_steps=20, turn_steps=5)
    truth_b = G.make_pose(np.eye(3), [500.0, 0.0, 0.0]) @ truth_b  # another block, elsewhere in town
    meas_b, sigmas_b = vo_measurements(truth_b, seed=1)
    initial_b, odometry_b = odometry_graph(meas_b, sigmas_b, truth_b[0], first_id=1000)
    loop_b = GraphEdge("loop", 1000 + len(truth_b) - 1, 1000, G.relative_pose(truth_b[-1], truth_b[0]), LOOP_SIGMAS)
    edges_a = [*drive["odometry"], drive["true_loop"]]
    edges_b = [*odometry_b, loop_b]
    initial = {**drive["initial"], **initial_b}

    both = optimise_pose_graph(initial, edges_a + edges_b, [0, 1000])

    for anchor in (0, 1000):
        np.testing.assert_allclose(both.poses[anchor], initial[anchor], atol=1e-6)
    alone = optimise_pose_graph(initial_b, edges_b, [1000])
    for key in initial_b:  # the sessions share nothing, so neither moves the other
        np.testing.assert_allclose(both.poses[key], alone.poses[key], atol=1e-5)
    assert position_rmse(both.poses, truth_b, first_id=1000) < 0.25 * position_rmse(initial_b, truth_b, first_id=1000)
    with pytest.raises(ConfigError, match="node 1000"):
        optimise_pose_graph(initial, edges_a + edges_b, [0])


# --------------------------------------------------------------------------- Sim(3)


@pytest.mark.parametrize("kernel", ["none", "cauchy"])
def test_sim3_corrects_scale_drift_that_pose3_cannot(kernel: str) -> None:
    truth = rectangle_drive()
    n = len(truth)
    meas, sigmas = vo_measurements(truth, seed=0, scale_end=1.3)
    initial, odometry = odometry_graph(meas, sigmas, truth[0])
    edges = [*odometry, GraphEdge("loop", n - 1, 0, G.relative_pose(truth[-1], truth[0]), LOOP_SIGMAS)]

    pose3 = optimise_pose_graph(initial, edges, [0], PoseGraphConfig(robust_kernel=kernel))
    sim3 = optimise_pose_graph(initial, edges, [0], PoseGraphConfig(robust_kernel=kernel, similarity=True))

    rmse_pose3 = position_rmse(pose3.poses, truth)
    rmse_sim3 = position_rmse(sim3.poses, truth)
    assert rmse_sim3 < 0.5 * rmse_pose3
    assert sim3.outlier_edges == []
    # the node scales are metres per VO unit: 1 at the anchor, falling towards 1 / 1.3 at the end
    assert sim3.scales[0] == pytest.approx(1.0, abs=1e-6)
    assert 0.7 < sim3.scales[n - 1] < 0.9
    for T in sim3.poses.values():
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)


def test_sim3_nodes_read_back_as_the_metric_poses_the_edges_describe() -> None:
    truth = rectangle_drive(side_steps=10, turn_steps=5)
    n = len(truth)
    rel = G.relative_from_trajectory(truth)
    sigmas = odometry_sigmas(2.0, 0.0)
    edges = [GraphEdge("odometry", k, k + 1, T, sigmas) for k, T in enumerate(rel)]
    edges.append(GraphEdge("loop", n - 1, 0, G.relative_pose(truth[-1], truth[0]), LOOP_SIGMAS))
    # exact edges, truth as the start: nothing to correct, and any mix-up of c with c / s shows
    result = optimise_pose_graph(dict(enumerate(truth)), edges, [3], PoseGraphConfig(similarity=True))
    for i, T in enumerate(truth):
        np.testing.assert_allclose(result.poses[i], T, atol=1e-6)
        assert result.scales[i] == pytest.approx(1.0, abs=1e-6)
    assert max(result.edge_chi2) < 1e-6


def test_metric_loop_factor_jacobian_matches_finite_differences() -> None:
    S = [
        gtsam.Similarity3(gtsam.Rot3.RzRyRx(0.1, -0.4, 0.3), np.array([1.0, -2.0, 0.5]), 0.8),
        gtsam.Similarity3(gtsam.Rot3.RzRyRx(-0.2, 0.7, 0.1), np.array([3.0, 1.0, -1.0]), 1.3),
    ]
    measured = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.05, 0.2, -0.1), np.array([0.5, 0.2, 2.0]))
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(6), [0, 1], _metric_between_sim3(measured))
    values = gtsam.Values()
    for key, s in enumerate(S):
        values.insert(key, s)
    analytic, _ = factor.linearize(values).jacobian()
    numeric = np.zeros((6, 14))
    h = 1e-6
    for key, s in enumerate(S):
        for d in range(7):
            step = np.zeros(7)
            step[d] = h
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            plus.update(key, s.retract(step))
            minus.update(key, s.retract(-step))
            numeric[:, 7 * key + d] = (factor.unwhitenedError(plus) - factor.unwhitenedError(minus)).ravel() / (2 * h)
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)


def test_gnc_needs_pose3_nodes(drive: dict) -> None:
    with pytest.raises(ConfigError, match="Pose3"):
        optimise_pose_graph(
            drive["initial"], drive["odometry"], [0], PoseGraphConfig(robust_kernel="gnc", similarity=True)
        )


# --------------------------------------------------------------------------- iSAM2


@pytest.mark.parametrize("kernel", ["none", "huber"])
def test_incremental_ends_where_batch_does(drive: dict, kernel: str) -> None:
    config = PoseGraphConfig(robust_kernel=kernel)
    edges = [*drive["odometry"], drive["true_loop"]]
    batch = optimise_pose_graph(drive["initial"], edges, [0], config)
    graph = IncrementalPoseGraph(config)
    n, chunk = len(drive["initial"]), 20
    for start in range(0, n, chunk):
        ids = range(start, min(start + chunk, n))
        new_edges = [e for e in edges if max(e.source, e.target) in ids]  # the loop arrives with the last chunk
        graph.add({i: drive["initial"][i] for i in ids}, new_edges, anchors=[0] if start == 0 else [])
    graph.refine(5)
    estimate = graph.estimate()
    assert sorted(estimate) == sorted(batch.poses)
    gap = max(np.linalg.norm(estimate[i][:3, 3] - batch.poses[i][:3, 3]) for i in estimate)
    assert gap < 0.03
    np.testing.assert_allclose(estimate[0], drive["initial"][0], atol=1e-6)


def test_incremental_refuses_bad_updates_and_keeps_its_state(drive: dict) -> None:
    graph = IncrementalPoseGraph()
    first = {i: drive["initial"][i] for i in range(10)}
    graph.add(first, drive["odometry"][:9], anchors=[0])
    with pytest.raises(ConfigError, match="added before"):
        graph.add({5: drive["initial"][5]}, [])
    with pytest.raises(ConfigError, match="unknown node 11"):
        graph.add({10: drive["initial"][10]}, drive["odometry"][9:12])
    island = GraphEdge("odometry", 500, 501, np.eye(4), odometry_sigmas(1.0, 0.0))
    with pytest.raises(ConfigError, match="no anchor"):
        graph.add({500: np.eye(4), 501: np.eye(4)}, [island])
    with pytest.raises(ConfigError, match="no edge and no anchor"):
        graph.add({10: drive["initial"][10], 77: np.eye(4)}, drive["odometry"][9:10])
    assert graph.nodes == frozenset(range(10))
    graph.add({10: drive["initial"][10]}, drive["odometry"][9:10])
    assert sorted(graph.estimate()) == list(range(11))
    with pytest.raises(ConfigError, match="batch-only"):
        IncrementalPoseGraph(PoseGraphConfig(robust_kernel="gnc"))
    with pytest.raises(ConfigError, match="Pose3"):
        IncrementalPoseGraph(PoseGraphConfig(similarity=True))


# --------------------------------------------------------------------------- validation


def test_edges_are_checked_on_construction() -> None:
    T, s = np.eye(4), odometry_sigmas(1.0, 0.0)
    with pytest.raises(ConfigError, match="kind"):
        GraphEdge("gps", 0, 1, T, s)
    with pytest.raises(ShapeError, match=r"\(3, 4\)"):
        GraphEdge("loop", 0, 1, T[:3], s)
    with pytest.raises(ShapeError, match=r"\(5,\)"):
        GraphEdge("loop", 0, 1, T, s[:5])
    with pytest.raises(ConfigError, match="positive"):
        GraphEdge("loop", 0, 1, T, np.array([1e-3, 1e-3, 0.0, 0.1, 0.1, 0.1]))
    with pytest.raises(ConfigError, match="rigid"):
        GraphEdge("loop", 0, 1, np.diag([2.0, 1.0, 1.0, 1.0]), s)
    stored = G.make_pose(G.so3_exp(np.array([0.3, -1.2, 0.7])), [1.0, 2.0, 3.0]).astype(np.float32)
    R = GraphEdge("loop", 0, 1, stored, s).T_source_target[:3, :3]  # a pose that went through float32
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    with pytest.raises(ConfigError, match="itself"):
        GraphEdge("loop", 3, 3, T, s)
    with pytest.raises(ConfigError, match="keyframe id"):
        GraphEdge("loop", -1, 3, T, s)


def test_graphs_and_configs_are_checked(drive: dict) -> None:
    initial, odometry = drive["initial"], drive["odometry"]
    stray = GraphEdge("loop", 0, 999, np.eye(4), LOOP_SIGMAS)
    with pytest.raises(ConfigError, match="unknown node 999"):
        optimise_pose_graph(initial, [*odometry, stray], [0])
    with pytest.raises(ConfigError, match="anchors is empty"):
        optimise_pose_graph(initial, odometry, [])
    with pytest.raises(ConfigError, match="not nodes"):
        optimise_pose_graph(initial, odometry, [999])
    with pytest.raises(ShapeError, match=r"node 7.*\(3, 3\)"):
        optimise_pose_graph({**initial, 7: np.eye(3)}, odometry, [0])
    with pytest.raises(ConfigError, match="robust_kernel"):
        PoseGraphConfig(robust_kernel="tukey")
    with pytest.raises(ConfigError, match="scale_sigma"):
        PoseGraphConfig(scale_sigma=0.0)
    config = PoseGraphConfig(robust_kernel="gnc", similarity=False, outlier_chi2=12.0)
    assert PoseGraphConfig.from_dict(config.to_dict()) == config


def test_odometry_sigmas_grow_with_distance_above_the_floors() -> None:
    short = odometry_sigmas(0.1, 0.0)
    np.testing.assert_allclose(short, [1e-3] * 3 + [0.02] * 3)  # both floors
    far = odometry_sigmas(10.0, 0.0)
    np.testing.assert_allclose(far[3:], 0.2)  # 2 % of 10 m
    np.testing.assert_allclose(far[:3], 2e-3)  # 0.0115 deg per metre
    turning = odometry_sigmas(10.0, math.radians(90))
    assert np.all(turning[:3] > far[:3]) and np.all(turning[3:] == far[3:])
    with pytest.raises(ConfigError):
        odometry_sigmas(-1.0, 0.0)
