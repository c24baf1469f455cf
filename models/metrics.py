"""KITTI odometry metrics, as the devkit's evaluate_odometry.cpp computes them, plus ATE.

The devkit (KITTI odometry benchmark, ``calcSequenceErrors``):

* path distances are accumulated in float32 along the ground-truth camera centres;
* a segment starts every 10 frames, for each length 100, 200, ..., 800 m;
* its last frame is the first frame whose path distance exceeds start + length;
* the error pose is ``inv(inv(E_f) E_l) · inv(G_f) G_l``;
* rotation error ``acos(clamp((trace - 1) / 2, -1, 1))`` and translation error ``|t|``,
  each divided by the segment length;
* the sequence figure is the plain mean over all segments of all lengths.

``t_err_percent`` is that mean translation error times 100, ``r_err_deg_per_m`` the mean
rotation error in degrees per metre (the paper's Table 1 units).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from models.errors import ShapeError
from models.geometry import relative_pose, rotation_angle, se3_inverse, umeyama_alignment

SEGMENT_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_FRAMES = 10


@dataclass(frozen=True)
class SegmentErrors:
    """Per-segment errors: (S,) arrays in the devkit's units (per metre, radians)."""

    first_frame: np.ndarray
    length_m: np.ndarray
    t_err: np.ndarray
    r_err_rad: np.ndarray


@dataclass(frozen=True)
class OdometryResult:
    t_err_percent: float
    r_err_deg_per_m: float
    ate_rmse_m: float
    segments: int
    frames: int

    def as_dict(self) -> dict[str, float]:
        """The three headline figures, the keys ``atdn eval odometry --json`` prints."""
        d = asdict(self)
        return {k: d[k] for k in ("t_err_percent", "r_err_deg_per_m", "ate_rmse_m")}

    def summary(self) -> str:
        return (
            f"t_err {self.t_err_percent:.3f} %   r_err {self.r_err_deg_per_m:.5f} deg/m   "
            f"ATE {self.ate_rmse_m:.3f} m   ({self.segments} segments over {self.frames} frames)"
        )


def _check_pair(gt: np.ndarray, est: np.ndarray) -> None:
    for name, arr in (("gt", gt), ("est", est)):
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise ShapeError(f"{name} poses: expected (N, 4, 4), got {arr.shape}")
    if len(gt) != len(est):
        raise ShapeError(f"ground truth has {len(gt)} poses but the estimate has {len(est)}")


def trajectory_distances_f32(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length along camera centres, accumulated in float32 like the devkit."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).astype(np.float32)
    return np.concatenate([np.zeros(1, np.float32), np.cumsum(steps, dtype=np.float32)])


def segment_errors(
    gt: np.ndarray,
    est: np.ndarray,
    lengths_m: tuple[float, ...] = SEGMENT_LENGTHS_M,
    step_frames: int = STEP_FRAMES,
) -> SegmentErrors:
    """The devkit's ``calcSequenceErrors`` over (N, 4, 4) ground-truth and estimated poses."""
    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    _check_pair(gt, est)
    dist = trajectory_distances_f32(gt)
    firsts_all = np.arange(0, len(gt), step_frames)
    f_list, l_list, t_list, r_list = [], [], [], []
    for length in lengths_m:
        # first frame i >= first with dist[i] > dist[first] + length (dist is non-decreasing)
        target = dist[firsts_all] + np.float32(length)
        last = np.searchsorted(dist, target, side="right")
        ok = last < len(gt)
        firsts, lasts = firsts_all[ok], last[ok]
        if len(firsts) == 0:
            continue
        delta_gt = relative_pose(gt[firsts], gt[lasts])
        delta_est = relative_pose(est[firsts], est[lasts])
        err = se3_inverse(delta_est) @ delta_gt
        f_list.append(firsts)
        l_list.append(np.full(len(firsts), length))
        t_list.append(np.linalg.norm(err[:, :3, 3], axis=1) / length)
        r_list.append(rotation_angle(err[:, :3, :3]) / length)
    if not f_list:
        empty = np.zeros(0)
        return SegmentErrors(empty.astype(int), empty, empty, empty)
    order = np.lexsort((np.concatenate(l_list), np.concatenate(f_list)))
    return SegmentErrors(
        first_frame=np.concatenate(f_list)[order],
        length_m=np.concatenate(l_list)[order],
        t_err=np.concatenate(t_list)[order],
        r_err_rad=np.concatenate(r_list)[order],
    )


def ate_rmse(gt: np.ndarray, est: np.ndarray, with_scale: bool = False) -> float:
    """Absolute trajectory error (RMSE of camera centres, metres) after Umeyama alignment.

    Rigid (SE(3)) by default: the VO claims metric scale, so scale is not forgiven.
    """
    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    _check_pair(gt, est)
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    if len(gt) < 3:
        return float(np.sqrt(np.mean(np.sum((p_gt - p_est) ** 2, axis=1))))
    R, t, s = umeyama_alignment(p_est, p_gt, with_scale=with_scale)
    aligned = s * p_est @ R.T + t
    return float(np.sqrt(np.mean(np.sum((aligned - p_gt) ** 2, axis=1))))


def evaluate_odometry(gt: np.ndarray, est: np.ndarray) -> OdometryResult:
    """t_err %, r_err deg/m (devkit) and rigid ATE RMSE for one sequence.

    A trajectory shorter than 100 m has no devkit segment; its t_err/r_err are NaN.
    """
    seg = segment_errors(gt, est)
    n = len(seg.t_err)
    t = float(np.mean(seg.t_err) * 100.0) if n else math.nan
    r = float(np.degrees(np.mean(seg.r_err_rad))) if n else math.nan
    return OdometryResult(t_err_percent=t, r_err_deg_per_m=r, ate_rmse_m=ate_rmse(gt, est), segments=n, frames=len(gt))
