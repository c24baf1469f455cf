"""Camera vibration for synthetic routes: the pitch, roll and sway a real car has.

KITTI-00's ground truth, measured: per-frame pitch changes of 0.21° std that oscillate with a
period of about 6 frames (lag-1 autocorrelation 0.59, lag-3 -0.53: the suspension at ~1.7 Hz),
per-frame roll changes of 0.16° std, absolute high-passed pitch of 0.42° and roll of 0.67° std,
and a lateral velocity in the camera frame (tx) that drifts slowly (lag-1 autocorrelation 0.88):
the camera is not aligned with the direction of travel. A smooth procedural route has none of
this, and a VO net trained on it never learns to see pitch or roll. :func:`add_vibration`
puts it back, deterministically from a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.errors import ShapeError
from models.geometry import euler_to_matrix, make_pose


@dataclass(frozen=True)
class Vibration:
    """Amplitudes (standard deviations) of the perturbation, in degrees and metres."""

    pitch_deg: float = 0.28
    roll_deg: float = 0.26
    yaw_offset_deg: float = 1.2  # slow misalignment of the camera with the direction of travel
    bounce_m: float = 0.01
    period_frames: float = 7.0  # suspension oscillation
    damping: float = 0.25  # per period: how quickly one oscillation dies out


def _oscillation(n: int, rng: np.random.Generator, period: float, damping: float) -> np.ndarray:
    """A unit-variance AR(2) process that rings at ``period`` frames."""
    r = float(np.exp(-damping * 2 * np.pi / period))
    a1, a2 = 2 * r * np.cos(2 * np.pi / period), -r * r
    x = np.zeros(n + 200)
    e = rng.normal(size=n + 200)
    for i in range(2, n + 200):
        x[i] = a1 * x[i - 1] + a2 * x[i - 2] + e[i]
    x = x[200:]
    return x / max(float(x.std()), 1e-12)


def _slow(n: int, rng: np.random.Generator, corr: float = 0.995) -> np.ndarray:
    x = np.zeros(n)
    e = rng.normal(size=n)
    for i in range(1, n):
        x[i] = corr * x[i - 1] + e[i]
    return (x - x.mean()) / max(float(x.std()), 1e-12)


def add_vibration(poses: np.ndarray, seed: int, vib: Vibration | None = None) -> np.ndarray:
    """Perturb T_world_camera poses (N, 4, 4) by a camera-frame rotation and a vertical bounce.

    The camera centres stay on the route (up to the bounce), so the world built around the
    route is unchanged; only where the camera looks, and how it shakes, changes.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ShapeError(f"add_vibration: expected (N, 4, 4), got {poses.shape}")
    vib = vib or Vibration()
    n = len(poses)
    rng = np.random.default_rng(seed)
    pitch = np.radians(vib.pitch_deg) * (
        0.8 * _oscillation(n, rng, vib.period_frames, vib.damping) + 0.6 * _slow(n, rng)
    )
    roll = np.radians(vib.roll_deg) * (0.6 * _oscillation(n, rng, vib.period_frames, vib.damping) + 0.8 * _slow(n, rng))
    yaw = np.radians(vib.yaw_offset_deg) * _slow(n, rng, corr=0.998)
    bounce = vib.bounce_m * _oscillation(n, rng, vib.period_frames, vib.damping)
    # KITTI camera axes: x right (pitch), y down (yaw), z forward (roll)
    R = euler_to_matrix(np.stack([yaw, pitch, roll], -1), "yxz")
    out = poses @ make_pose(R, np.zeros((n, 3)))
    out[:, 1, 3] += bounce  # world y is down
    return out
