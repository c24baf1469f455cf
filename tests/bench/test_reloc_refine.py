"""bench.reloc_refine's scoring, on poses whose errors are known exactly."""

from __future__ import annotations

import numpy as np

from bench.reloc_refine import pose_errors, summary
from models.geometry import make_pose, so3_exp


def test_pose_errors_are_the_position_gap_and_the_rotation_angle() -> None:
    truth = make_pose(so3_exp(np.array([0.0, 0.3, 0.0])), [10.0, 0.0, 5.0])
    est = truth @ make_pose(so3_exp(np.array([0.0, 0.0, np.radians(2.0)])), [0.0, 0.0, 0.0])
    est[:3, 3] += [0.3, 0.0, 0.4]
    m, deg = pose_errors(est, truth)
    assert abs(m - 0.5) < 1e-12
    assert abs(deg - 2.0) < 1e-9
    assert pose_errors(truth, truth) == (0.0, 0.0)


def test_summary_is_the_median_and_p90_and_says_nothing_of_nothing() -> None:
    s = summary([float(x) for x in range(11)])
    assert s == {"median": 5.0, "p90": 9.0}
    assert all(np.isnan(v) for v in summary([]).values())
