"""Classical baselines measured beside the networks, on the same frames.

* :func:`orb_odometry`: OpenCV ORB features, brute-force Hamming matching, the essential
  matrix (RANSAC) and recoverPose, frame to frame, with the translation scale taken from the
  ground truth, as is usual for monocular baselines.
* :func:`thumbnail_descriptors`: the trivial place-recognition baseline, 32x10 grey
  thumbnails compared by L2 distance.
* :func:`hog_descriptors`: a classical global descriptor from a real library, scikit-image's
  HOG over the whole image.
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


HOG_IMAGE_SIZE = (160, 48)  # (width, height): the service images' 416x128, about 2.6x smaller


def hog_descriptors(images: Sequence[np.ndarray] | np.ndarray, size: tuple[int, int] = HOG_IMAGE_SIZE) -> np.ndarray:
    """(N, D) float32: HOG (Dalal and Triggs; scikit-image's, as OpenCV 5 no longer ships it) over
    the whole image, a classical global place descriptor, unit-norm.

    Each image is made grey and resized to ``size``; 16x16 blocks of 8x8 cells with 9
    orientation bins, stepped by 8 pixels (19 x 5 blocks at 160x48: D = 3420). Gradients
    see neither exposure nor a uniform haze, and blocks are contrast-normalised, so it is
    a stronger baseline than thumbnails where the light changes and a weaker one where the
    view shifts.
    """
    import cv2

    w, h = size
    if w % 8 or h % 8 or w < 16 or h < 16:
        raise ShapeError(f"hog_descriptors: size must be multiples of 8, at least 16, got {size}")
    from skimage.feature import hog

    out = []
    for im in images:
        grey = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im
        small = cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        d = hog(small, orientations=9, pixels_per_cell=(8, 8), cells_per_block=(2, 2), block_norm="L2-Hys")
        d = np.asarray(d, dtype=np.float32)
        out.append(d / max(float(np.linalg.norm(d)), 1e-6))
    return np.stack(out)
