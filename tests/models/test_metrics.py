import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import cli
from models import geometry as G
from models.data.kitti import read_kitti_poses, write_kitti_poses
from models.errors import ShapeError
from models.metrics import ate_rmse, evaluate_odometry, segment_errors
from tests.utils.paths import require_kitti00


def straight_drive(n: int = 1200, step: float = 1.0) -> np.ndarray:
    return np.stack([G.make_pose(np.eye(3), [0.0, 0.0, i * step]) for i in range(n)])


def devkit_literal(gt: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    """A line-by-line port of evaluate_odometry.cpp's calcSequenceErrors, as the reference."""
    dist = [np.float32(0.0)]
    for i in range(1, len(gt)):
        d = gt[i - 1, :3, 3] - gt[i, :3, 3]
        dist.append(np.float32(dist[i - 1] + np.float32(math.sqrt(float(d @ d)))))
    errs_t, errs_r = [], []
    for first in range(0, len(gt), 10):
        for length in (100, 200, 300, 400, 500, 600, 700, 800):
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            dgt = np.linalg.inv(gt[first]) @ gt[last]
            dres = np.linalg.inv(est[first]) @ est[last]
            e = np.linalg.inv(dres) @ dgt
            d = 0.5 * (e[0, 0] + e[1, 1] + e[2, 2] - 1.0)
            errs_r.append(math.acos(max(min(d, 1.0), -1.0)) / length)
            errs_t.append(float(np.linalg.norm(e[:3, 3])) / length)
    return float(np.mean(errs_t)) * 100, float(np.degrees(np.mean(errs_r)))


def test_perfect_estimate_has_zero_error():
    gt = straight_drive()
    r = evaluate_odometry(gt, gt.copy())
    assert r.t_err_percent == pytest.approx(0.0, abs=1e-9)
    assert r.r_err_deg_per_m == pytest.approx(0.0, abs=1e-6)
    assert r.ate_rmse_m == pytest.approx(0.0, abs=1e-9)


def test_scale_error_gives_that_percentage():
    gt = straight_drive()
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    r = evaluate_odometry(gt, est)
    # a devkit segment ends at the first frame past L metres, here L + 1 m, yet is divided by L
    segs = segment_errors(gt, est)
    assert r.t_err_percent == pytest.approx(np.mean(2.0 * (segs.length_m + 1) / segs.length_m), rel=1e-9)
    assert r.r_err_deg_per_m == pytest.approx(0.0, abs=1e-6)


def test_constant_yaw_drift_gives_expected_rotation_error():
    # 0.01 degrees of yaw error per 1 m frame: a segment of L metres has L*0.01 deg error
    gt = straight_drive()
    rel = G.relative_from_trajectory(gt)
    drift = G.make_pose(G.so3_exp(np.array([0.0, np.radians(0.01), 0.0])), np.zeros(3))
    est = G.trajectory_from_relative(rel @ drift)
    r = evaluate_odometry(gt, est)
    # the devkit segment spans one frame more than its length in metres (first frame past it)
    segs = segment_errors(gt, est)
    expected = np.mean(np.degrees(segs.r_err_rad))
    assert r.r_err_deg_per_m == pytest.approx(expected)
    assert r.r_err_deg_per_m == pytest.approx(0.01, rel=0.02)


def test_vectorised_metric_matches_literal_devkit_port():
    rng = np.random.default_rng(3)
    rel_gt = np.stack(
        [G.make_pose(G.so3_exp(rng.normal(size=3) * [0.002, 0.02, 0.002]), [0, 0, 0.9]) for _ in range(700)]
    )
    noise = np.stack(
        [G.make_pose(G.so3_exp(rng.normal(size=3) * 0.002), rng.normal(size=3) * 0.02) for _ in range(700)]
    )
    gt = G.trajectory_from_relative(rel_gt)
    est = G.trajectory_from_relative(rel_gt @ noise)
    r = evaluate_odometry(gt, est)
    t_ref, r_ref = devkit_literal(gt, est)
    assert r.t_err_percent == pytest.approx(t_ref, rel=1e-9)
    assert r.r_err_deg_per_m == pytest.approx(r_ref, rel=1e-9)


def test_short_trajectory_has_no_segments():
    gt = straight_drive(50)
    r = evaluate_odometry(gt, gt)
    assert r.segments == 0
    assert math.isnan(r.t_err_percent)


def test_length_mismatch_is_an_error():
    with pytest.raises(ShapeError, match="1200 poses but the estimate has 1199"):
        evaluate_odometry(straight_drive(), straight_drive(1199))


def test_ate_is_rigid_by_default():
    gt = straight_drive(200)
    est = gt.copy()
    est[:, :3, 3] *= 0.5
    assert ate_rmse(gt, est) > 10.0
    assert ate_rmse(gt, est, with_scale=True) == pytest.approx(0.0, abs=1e-6)


def test_reproduces_published_orb_slam2_sequence_00():
    root = require_kitti00()
    gt = read_kitti_poses(root / "KITTI_00_gt.txt")
    orb = read_kitti_poses(root / "KITTI_00_ORB.txt")
    r = evaluate_odometry(gt, orb)
    # ORB-SLAM2 (stereo) on KITTI 00, as published: 0.70 % and 0.25 deg/100 m
    assert r.t_err_percent == pytest.approx(0.70, abs=0.01)
    assert r.r_err_deg_per_m == pytest.approx(0.0025, abs=0.0001)


def test_cli_json_and_plot(tmp_path):
    gt = straight_drive(300)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    res = CliRunner().invoke(
        cli,
        [
            "eval",
            "odometry",
            "--gt",
            str(tmp_path / "gt.txt"),
            "--est",
            str(tmp_path / "est.txt"),
            "--json",
            "--plot",
            str(tmp_path / "fig.png"),
        ],
    )
    assert res.exit_code == 0, res.output
    payload = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(payload) == {"t_err_percent", "r_err_deg_per_m", "ate_rmse_m"}
    # segments of 100 and 200 m, each one frame (1 m) longer than its nominal length
    assert payload["t_err_percent"] == pytest.approx(np.mean([1.0 * 101 / 100] * 20 + [1.0 * 201 / 200] * 10), rel=1e-9)
    png = (tmp_path / "fig.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
