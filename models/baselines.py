"""Classical baselines measured beside the networks, on the same frames.

* :func:`orb_odometry`: OpenCV ORB features, brute-force Hamming matching, the essential
  matrix (RANSAC) and recoverPose, frame to frame, with the translation scale taken from the
  ground truth, as is usual for monocular baselines.
* :func:`thumbnail_descriptors`: the trivial place-recognition baseline, 32x10 grey
  thumbnails compared by L2 distance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from models.data.kitti import Intrinsics
from models.errors import ShapeError
from models.geometry import make_pose, relative_from_trajectory, trajectory_from_relative


@dataclass
class OrbResult:
    poses: np.ndarray  # (N, 4, 4)
    failures: int  # pairs where no essential matrix was found: the previous motion was reused


def orb_odometry(
    images: Sequence[np.ndarray] | np.ndarray,
    intrinsics: Intrinsics,
    gt_poses: np.ndarray,
    features: int = 2000,
    threshold_px: float = 1.0,
) -> OrbResult:
    """Frame-to-frame ORB + essential-matrix VO over grey (N, H, W) images, GT-scaled."""
    import cv2

    if len(images) != len(gt_poses):
        raise ShapeError(f"orb_odometry: {len(images)} images but {len(gt_poses)} poses")
    h, w = np.asarray(images[0]).shape[:2]
    K = intrinsics.scaled(w, h).K
    orb = cv2.ORB_create(nfeatures=features)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    gt_rel = relative_from_trajectory(gt_poses)
    scales = np.linalg.norm(gt_rel[:, :3, 3], axis=1)
    rel = np.empty_like(gt_rel)
    failures = 0
    prev = make_pose(np.eye(3), np.array([0.0, 0.0, 1.0]))
    kp_prev, des_prev = orb.detectAndCompute(np.asarray(images[0]), None)
    for i in range(1, len(images)):
        kp, des = orb.detectAndCompute(np.asarray(images[i]), None)
        T = None
        if des is not None and des_prev is not None and len(kp) >= 8 and len(kp_prev) >= 8:
            matches = matcher.match(des_prev, des)
            if len(matches) >= 8:
                p1 = np.array([kp_prev[m.queryIdx].pt for m in matches], dtype=np.float64)
                p2 = np.array([kp[m.trainIdx].pt for m in matches], dtype=np.float64)
                try:
                    E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.RANSAC, prob=0.999, threshold=threshold_px)
                except cv2.error:  # degenerate samples (e.g. no parallax): OpenCV's solver asserts
                    E = None
                if E is not None and E.shape == (3, 3):
                    _, R, t, _ = cv2.recoverPose(E, p1, p2, K, mask=mask)
                    # recoverPose returns T_2_1; the KITTI relative pose is its inverse
                    t12 = -R.T @ t.ravel()
                    n = np.linalg.norm(t12)
                    if n > 1e-9:
                        T = make_pose(R.T, t12 / n * scales[i - 1])
        if T is None:
            failures += 1
            T = make_pose(prev[:3, :3], prev[:3, 3] / max(np.linalg.norm(prev[:3, 3]), 1e-9) * scales[i - 1])
        rel[i - 1] = prev = T
        kp_prev, des_prev = kp, des
    return OrbResult(poses=trajectory_from_relative(rel, start=gt_poses[0]), failures=failures)


def thumbnail_descriptors(images: Sequence[np.ndarray] | np.ndarray, size: tuple[int, int] = (32, 10)) -> np.ndarray:
    """(N, 320) float32: grey thumbnails of ``size`` = (width, height), zero-mean and unit-norm.

    Normalising each thumbnail makes the baseline robust to global exposure, which is the
    least a fair baseline should have.
    """
    import cv2

    out = []
    for im in images:
        grey = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im
        t = cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
        t -= t.mean()
        out.append(t / max(float(np.linalg.norm(t)), 1e-6))
    return np.stack(out)
