"""Analytic scenes for flow and pose tests: a depth map, a known motion, the exact flow."""

from __future__ import annotations

import numpy as np

from models.data.kitti import Intrinsics
from models.geometry import se3_inverse


def street_depth(width: int, height: int, intr: Intrinsics, camera_height: float = 1.65) -> np.ndarray:
    """Depth (H, W) of a ground plane below the camera and walls 6 m to each side; sky far away."""
    u = (np.arange(width) - intr.cx) / intr.fx
    v = (np.arange(height) - intr.cy) / intr.fy
    ru, rv = np.meshgrid(u, v)
    depth = np.full((height, width), 200.0)
    with np.errstate(divide="ignore"):
        ground = np.where(rv > 1e-3, camera_height / rv, np.inf)
        wall = np.where(np.abs(ru) > 1e-3, 6.0 / np.abs(ru), np.inf)
    return np.minimum(np.minimum(ground, wall), depth)


def analytic_flow(depth: np.ndarray, intr: Intrinsics, T_1_2: np.ndarray) -> np.ndarray:
    """Flow (2, H, W) taking pixels of camera 1 to camera 2 for the motion T_1_2 (KITTI convention)."""
    H, W = depth.shape
    us, vs = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    X = np.stack([(us - intr.cx) / intr.fx * depth, (vs - intr.cy) / intr.fy * depth, depth], -1)
    T_2_1 = se3_inverse(T_1_2)
    X2 = X @ T_2_1[:3, :3].T + T_2_1[:3, 3]
    u2 = intr.fx * X2[..., 0] / X2[..., 2] + intr.cx
    v2 = intr.fy * X2[..., 1] / X2[..., 2] + intr.cy
    return np.stack([u2 - us, v2 - vs]).astype(np.float32)
