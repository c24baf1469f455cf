"""Two-view geometry of dense flow: the essential matrix and the road plane's metric scale.

What geometric VO, loop verification and relocalization's refinement share:

* :func:`consistent_points`: the grid points whose forward and backward flow agree;
* :func:`refine_essential`: the robust (Cauchy) Sampson fit of the rotation and translation
  direction, started from a prior motion (the net's, or a MAGSAC++ solution);
* :func:`front_share`: the cheirality test that gives the translation its sign;
* :func:`moving_points`: the points no static point could be, left out of the fit;
* :func:`motion_from_essential`: the motion an essential matrix stands for, by the same test;
* :func:`essential_from_flow`: OpenCV's MAGSAC++ from scratch, the reference it is measured
  against;
* :func:`road_points`: the correspondences on the road, triangulated;
* :func:`ground_scale`: the metric length of the translation from the road plane and the
  camera's mounting height.

Conventions: poses are KITTI's T_1_2 (points move from camera 2 to camera 1 coordinates by
``X1 = R X2 + t``); pixels are at the resolution of the intrinsics passed in.
"""

from __future__ import annotations

import numpy as np

from models.data.kitti import Intrinsics
from models.errors import ShapeError
from models.geometry import hat, so3_exp

# The Cauchy scale of the Sampson fit, in pixels. DIS's errors are heavy-tailed, and the tail
# is biased (where the flow varies fast: the near road, object edges), so a tight kernel
# that leaves most of the weight to the best-fitting tenth of a pixel is what removes the bias.
# Measured on geometric VO (runs/bench, BENCHMARKS §3): at 0.5 px the held-out route drifts by
# 0.0054 deg/m, at 0.15 px by 0.0024; on four procedural drives r_err falls by 12-34 %.
FIT_SCALE_PX = 0.15


def essential_from_flow(
    flow: np.ndarray,
    intrinsics: Intrinsics,
    step: int = 4,
    border: int = 4,
    threshold_px: float = 0.5,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Relative pose from one dense flow (2, H, W) via MAGSAC++ and recoverPose.

    Returns (R, t_unit, inlier_share) for the motion T_1_2 (KITTI convention: points move
    from camera 1 to camera 2 coordinates), or None when OpenCV finds no model.
    """
    import cv2

    if flow.ndim != 3 or flow.shape[0] != 2:
        raise ShapeError(f"essential_from_flow: expected (2, H, W), got {flow.shape}")
    _, H, W = flow.shape
    ys, xs = np.mgrid[border : H - border : step, border : W - border : step]
    p1 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    p2 = p1 + flow[:, ys.ravel(), xs.ravel()].T.astype(np.float64)
    K = intrinsics.scaled(W, H).K
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=threshold_px)
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, mask2 = cv2.recoverPose(E, p1, p2, K, mask=mask.copy())
    share = float((mask2 > 0).mean())
    # recoverPose gives x2 = R x1 + t, i.e. T_2_1; the KITTI relative pose T_1_2 is its inverse
    R12 = R.T
    t12 = -R.T @ t.ravel()
    n = np.linalg.norm(t12)
    if not np.isfinite(n) or n < 1e-9:
        return None
    return R12, t12 / n, share


def consistent_points(
    flow_fwd: np.ndarray, flow_bwd: np.ndarray | None, step: int = 8, border: int = 4, max_fb_px: float = 0.15
) -> tuple[np.ndarray, np.ndarray]:
    """Grid points (2, N) of image 1 and where the flow takes them, (2, N), in pixels.

    With the backward flow, only points whose forward-backward round trip returns within
    ``max_fb_px`` are kept: DIS is biased where the flow varies fast (the near road), and
    measured on the KITTI-00-route drive that bias alone pitched the estimate by 0.03°/frame.
    """
    import cv2

    _, H, W = flow_fwd.shape
    ys, xs = np.mgrid[border : H - border : step, border : W - border : step]
    ys, xs = ys.ravel(), xs.ravel()
    f = flow_fwd[:, ys, xs].astype(np.float64)
    if flow_bwd is not None:
        mx = (xs + f[0]).astype(np.float32)[None]
        my = (ys + f[1]).astype(np.float32)[None]
        bx = cv2.remap(np.ascontiguousarray(flow_bwd[0]), mx, my, cv2.INTER_LINEAR, borderValue=1e3)[0]
        by = cv2.remap(np.ascontiguousarray(flow_bwd[1]), mx, my, cv2.INTER_LINEAR, borderValue=1e3)[0]
        keep = np.hypot(f[0] + bx, f[1] + by) < max_fb_px
        xs, ys, f = xs[keep], ys[keep], f[:, keep]
    p1 = np.stack([xs, ys]).astype(np.float64)
    return p1, p1 + f


def refine_essential(
    p1: np.ndarray,
    p2: np.ndarray,
    intrinsics: Intrinsics,
    init: np.ndarray,
    scale_px: float = FIT_SCALE_PX,
    iterations: int = 10,
    reject_moving: bool = False,
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The essential matrix of dense correspondences, refined from the net's estimate.

    Minimises the robust (Cauchy, ``scale_px``, :data:`FIT_SCALE_PX`) Sampson distance over the
    rotation and the translation direction by iteratively reweighted Gauss-Newton. Started from the net's
    motion, it needs no RANSAC: the net is already in the basin, which is what makes a
    per-frame fit affordable at ingest rates. The translation's sign is the one that puts the
    points in front of the cameras (:func:`front_share`). Returns (R, t_unit, inlier share) of T_1_2,
    or None when there are too few points or no baseline.

    ``reject_moving`` leaves out, after :data:`REJECT_AFTER` iterations, the points that no
    static point could be (:func:`moving_points`) for the rest of the fit.

    Shape: p1, p2 (2, N) pixels at ``intrinsics``' resolution; init (6,) the net's vector.
    """
    n_pts = p1.shape[1]
    speed = float(np.linalg.norm(init[:3]))
    if n_pts < 30 or speed < 1e-6:
        return None
    Ki = np.linalg.inv(intrinsics.K)
    x1 = Ki @ np.vstack([p1, np.ones(n_pts)])
    x2 = Ki @ np.vstack([p2, np.ones(n_pts)])
    t0 = init[:3] / speed
    a = np.array([1.0, 0.0, 0.0]) if abs(t0[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(t0, a)
    u /= np.linalg.norm(u)
    v = np.cross(t0, u)
    focal = float(intrinsics.fx)

    def residuals(P: np.ndarray) -> np.ndarray:
        """Sampson distances in pixels (K, N) of K parameter vectors (K, 5) at once."""
        t = t0 + P[:, 3:4] * u + P[:, 4:5] * v
        t = t / np.linalg.norm(t, axis=1, keepdims=True)
        # X1 = R X2 + t: the epipolar constraint of T_1_2 is x1^T [t]x R x2 = 0
        E = hat(t) @ so3_exp(P[:, :3])
        k = len(P)
        # as two plain 2-d products (the K matrices stacked), and of E^T x1 only the two rows
        # the Sampson denominator reads, rather than batched 3x3 products (BENCHMARKS §11g)
        Ex2 = (E.reshape(3 * k, 3) @ x2).reshape(k, 3, n_pts)
        Etx1 = (np.ascontiguousarray(np.transpose(E[:, :, :2], (0, 2, 1))).reshape(2 * k, 3) @ x1).reshape(k, 2, n_pts)
        err = np.einsum("in,kin->kn", x1, Ex2)
        denom = Ex2[:, 0] ** 2 + Ex2[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
        return err / np.sqrt(denom + 1e-18) * focal

    p = np.concatenate([init[3:], [0.0, 0.0]])
    steps = np.array([1e-6, 1e-6, 1e-6, 1e-5, 1e-5])
    probes = np.vstack([np.zeros(5), np.diag(steps)])  # p, then p nudged along each parameter
    keep = np.ones(n_pts)
    for k in range(iterations):
        R = residuals(p[None] + probes)  # one batched evaluation: the residual and its Jacobian
        r = R[0]
        if reject_moving and k == REJECT_AFTER:
            t = t0 + p[3] * u + p[4] * v
            static = ~moving_points(p1, p2, intrinsics, so3_exp(p[:3]), t / np.linalg.norm(t), r)
            if static.sum() >= 30:
                keep = static.astype(np.float64)
        w = keep / (1.0 + (r / scale_px) ** 2)
        J = ((R[1:] - r) / steps[:, None]).T
        JtW = J.T * w
        H = JtW @ J
        dp = -np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(5), JtW @ r)
        p = p + dp
        if np.abs(dp[:3]).max() < 1e-7 and np.abs(dp[3:]).max() < 1e-6:
            break
    r = residuals(p[None])[0]
    t = t0 + p[3] * u + p[4] * v
    if not np.all(np.isfinite(p)):
        return None
    R, t = so3_exp(p[:3]), t / np.linalg.norm(t)
    # the Sampson distance is the same for t and -t: the fit keeps its start's sign, and the
    # net's is wrong where moving traffic fools it (18 of 1,499 pairs of the held-out route's
    # traffic render, frames 0-1499, all at a stop). The points in front of both cameras decide.
    if front_share(p1, p2, intrinsics, R, t) < 0.5:
        t = -t
    return R, t, float(np.mean(np.abs(r) < 1.0))


# The motion field's residual: what a static point cannot do. A point more than this far off its
# epipolar line moves across it; one whose rays meet behind the cameras (parting by at least
# the parallax) moves along it faster than the camera. Rejecting both from the fit, on the
# held-out route's traffic render (frames 0-1499), finds 37 % of the points on moving cars and
# pedestrians with 54 % of the flagged points truly moving (the rest are half of a percent of
# the static points); the other 63 % move along their epipolar lines, where two views cannot
# tell them from a static point at another depth (BENCHMARKS §3).
REJECT_SAMPSON_PX = 1.0
REJECT_PARALLAX_PX = 0.5
REJECT_AFTER = 3  # iterations of the fit from the net's start before the test: near enough to judge


def sampson_distances(
    p1: np.ndarray, p2: np.ndarray, intrinsics: Intrinsics, R: np.ndarray, t_unit: np.ndarray
) -> np.ndarray:
    """Each correspondence's Sampson distance (N,) from the epipolar geometry of the motion
    (R, t_unit) of T_1_2, in pixels (signed): the residual :func:`refine_essential` fits.

    Shape: p1, p2 (2, N) pixels; R (3, 3), t_unit (3,).
    """
    Ki = np.linalg.inv(intrinsics.K)
    x1 = Ki @ np.vstack([p1, np.ones(p1.shape[1])])
    x2 = Ki @ np.vstack([p2, np.ones(p2.shape[1])])
    E = hat(t_unit) @ R
    Ex2, Etx1 = E @ x2, E.T @ x1
    denom = Ex2[0] ** 2 + Ex2[1] ** 2 + Etx1[0] ** 2 + Etx1[1] ** 2
    return np.einsum("in,in->n", x1, Ex2) / np.sqrt(denom + 1e-18) * float(intrinsics.fx)


def moving_points(
    p1: np.ndarray,
    p2: np.ndarray,
    intrinsics: Intrinsics,
    R: np.ndarray,
    t_unit: np.ndarray,
    sampson_px: np.ndarray,
    max_sampson_px: float = REJECT_SAMPSON_PX,
    min_parallax_px: float = REJECT_PARALLAX_PX,
) -> np.ndarray:
    """Which correspondences (N,) bool no static point could have made under the motion
    (R, t_unit) of T_1_2: off their epipolar line by more than ``max_sampson_px`` (their
    ``sampson_px`` (N,) distances), or meeting behind camera 1 with rays that part by at least
    ``min_parallax_px``. The translation's sign is the one most of the points put in front (as
    :func:`front_share` decides it), whatever ``t_unit``'s: a fit still on its start's sign
    would find every point behind.

    Shape: p1, p2 (2, N) pixels; R (3, 3), t_unit (3,).
    """
    signs = _depth_signs(p1, p2, intrinsics, R, t_unit, min_parallax_px)
    if np.sum(signs > 0) < np.sum(signs < 0):
        signs = -signs
    return (signs < 0) | (np.abs(sampson_px) > max_sampson_px)


def _unit_rays(p: np.ndarray, intrinsics: Intrinsics, R: np.ndarray | None = None) -> np.ndarray:
    """The unit viewing rays (3, N) of pixels (2, N), turned by ``R`` where given."""
    d = np.linalg.inv(intrinsics.K) @ np.vstack([p, np.ones(p.shape[1])])
    if R is not None:
        d = R @ d
    return d / np.linalg.norm(d, axis=0)


def _ray_depths(
    d1: np.ndarray, d2: np.ndarray, t_unit: np.ndarray, fx: float, min_parallax_px: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoint triangulation of unit rays d1 of camera 1 and d2 of camera 2, both (3, N) in
    camera 1's axes, with camera 2 at ``t_unit``: the depths (l1, l2) along each ray, where
    X1 = l1 d1 = l2 d2 + t, and whether the rays part by at least ``min_parallax_px`` (the
    depths of nearer-parallel rays are 0: too near parallel to say)."""
    cos = np.clip((d1 * d2).sum(0), -1.0, 1.0)
    parts = np.arccos(cos) * fx >= min_parallax_px
    b1, b2 = d1.T @ t_unit, -(d2.T @ t_unit)
    denom = np.where(parts, 1.0 - cos * cos, 1.0)
    l1 = np.where(parts, (b1 + cos * b2) / denom, 0.0)
    l2 = np.where(parts, (cos * b1 + b2) / denom, 0.0)
    return l1, l2, parts


def _depth_signs(
    p1: np.ndarray, p2: np.ndarray, intrinsics: Intrinsics, R: np.ndarray, t_unit: np.ndarray, min_parallax_px: float
) -> np.ndarray:
    """Per correspondence (N,): +1 where it triangulates in front of camera 1, -1 behind, 0
    where its rays part by less than ``min_parallax_px`` (too near parallel to say)."""
    l1, _, _ = _ray_depths(
        _unit_rays(p1, intrinsics), _unit_rays(p2, intrinsics, R), t_unit, float(intrinsics.fx), min_parallax_px
    )
    return np.sign(l1)


def motion_from_essential(
    E: np.ndarray,
    p1: np.ndarray,
    p2: np.ndarray,
    intrinsics: Intrinsics,
    min_parallax_px: float = REJECT_PARALLAX_PX,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The motion (R, t_unit) of T_1_2 an essential matrix stands for, and which points (N,)
    bool it puts in front of both cameras: of E's four decompositions, the one that puts the
    most there (the cheirality test of OpenCV's ``recoverPose``, on the midpoint depths of
    :func:`front_share`: 0.2 ms for 500 points against its 1 ms, BENCHMARKS §11i).

    Shape: E (3, 3) in OpenCV's convention (x2^T E x1 = 0 for the pixels p1 of image 1);
    p1, p2 (2, N) pixels.
    """
    import cv2

    Ra, Rb, t = cv2.decomposeEssentialMat(E)  # x2 = R x1 + t, so T_1_2 is (R^T, -R^T t)
    d1 = _unit_rays(p1, intrinsics)
    best: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
    for R21 in (Ra, Rb):
        R12 = R21.T
        d2_in_1 = _unit_rays(p2, intrinsics, R12)
        for sign in (1.0, -1.0):
            t12 = -sign * (R12 @ t.ravel())
            l1, l2, parts = _ray_depths(d1, d2_in_1, t12, float(intrinsics.fx), min_parallax_px)
            front = parts & (l1 > 0) & (l2 > 0)
            count = int(front.sum())
            if best is None or count > best[0]:
                best = (count, R12, t12 / np.linalg.norm(t12), front)
    assert best is not None
    return best[1], best[2], best[3]


def front_share(
    p1: np.ndarray,
    p2: np.ndarray,
    intrinsics: Intrinsics,
    R: np.ndarray,
    t_unit: np.ndarray,
    min_parallax_px: float = REJECT_PARALLAX_PX,
) -> float:
    """The share of correspondences that triangulate in front of camera 1 with the motion
    (R, t_unit) of T_1_2, of those whose rays part by at least ``min_parallax_px`` (nearer
    ones are as likely in front as behind): the cheirality test that tells t from -t. Measured
    with the right sign on the held-out route's base and traffic renders (frames 0-1499), it
    is at least 0.87 on every moving pair; 0.5 when no correspondence has the parallax.

    Shape: p1, p2 (2, N) pixels; R (3, 3), t_unit (3,).
    """
    signs = _depth_signs(p1, p2, intrinsics, R, t_unit, min_parallax_px)
    decided = signs != 0
    return float(np.mean(signs[decided] > 0)) if decided.any() else 0.5


def road_points(
    p1: np.ndarray,
    p2: np.ndarray,
    intrinsics: Intrinsics,
    R: np.ndarray,
    t_unit: np.ndarray,
    prior_speed_m: float,
    camera_height_m: float,
    height_tolerance: float = 0.3,
) -> np.ndarray:
    """The correspondences that land on the road, triangulated in camera 1, in baseline units.

    Each correspondence is triangulated (midpoint) with the unit-length motion (R, t_unit); one
    that, at the net's ``prior_speed_m``, lands 3-25 m ahead, within 6 m sideways and
    ``camera_height_m`` below the camera, give or take ``height_tolerance`` of it, is taken for
    the road. Multiplied by the step's metric
    length, the points are in metres.

    Shape: p1, p2 (2, N) pixels; R (3, 3), t_unit (3,) of T_1_2; returns (3, M).
    """
    return select_road(triangulate(p1, p2, intrinsics, R, t_unit), prior_speed_m, camera_height_m, height_tolerance)


def triangulate(
    p1: np.ndarray, p2: np.ndarray, intrinsics: Intrinsics, R: np.ndarray, t_unit: np.ndarray
) -> np.ndarray:
    """Each correspondence triangulated (midpoint) in camera 1 with the unit-length motion
    (R, t_unit) of T_1_2, in baseline units; NaN where the rays are parallel or meet behind.

    Shape: p1, p2 (2, N) pixels; returns (3, N).
    """
    Ki = np.linalg.inv(intrinsics.K)
    d1 = Ki @ np.vstack([p1, np.ones(p1.shape[1])])
    d2 = R @ (Ki @ np.vstack([p2, np.ones(p2.shape[1])]))
    # X1 = λ1 d1 = λ2 R d2 + t: least-squares depths per correspondence (midpoint triangulation)
    a11, a12, a22 = (d1 * d1).sum(0), -(d1 * d2).sum(0), (d2 * d2).sum(0)
    b1, b2 = (d1 * t_unit[:, None]).sum(0), -(d2 * t_unit[:, None]).sum(0)
    det = a11 * a22 - a12 * a12
    ok = np.abs(det) > 1e-9
    lam = np.where(ok, (a22 * b1 - a12 * b2) / np.where(ok, det, 1.0), np.nan)
    with np.errstate(invalid="ignore"):
        lam = np.where(lam > 0, lam, np.nan)
    return d1 * lam


def select_road(
    X: np.ndarray, prior_speed_m: float, camera_height_m: float, height_tolerance: float = 0.3
) -> np.ndarray:
    """Of the points :func:`triangulate` gave (3, N), those :func:`road_points` takes for the road."""
    return X[:, road_mask(X, prior_speed_m, camera_height_m, height_tolerance)]


def road_mask(
    X: np.ndarray, prior_speed_m: float | np.ndarray, camera_height_m: float, height_tolerance: float = 0.3
) -> np.ndarray:
    """Which of the points (3, N) :func:`select_road` takes: (N,) bool, or (K, N) for K priors."""
    prior = np.asarray(prior_speed_m, dtype=np.float64)[..., None]
    with np.errstate(invalid="ignore"):
        return (
            np.isfinite(X[2])
            & (X[2] * prior > 3.0)
            & (X[2] * prior < 25.0)
            & (np.abs(X[1] * prior - camera_height_m) < height_tolerance * camera_height_m)
            & (np.abs(X[0] * prior) < 6.0)
        )


def ground_scale(
    p1: np.ndarray,
    p2: np.ndarray,
    intrinsics: Intrinsics,
    R: np.ndarray,
    t_unit: np.ndarray,
    prior_speed_m: float,
    camera_height_m: float,
    min_points: int = 15,
    max_tilt: float = 0.25,
    road: np.ndarray | None = None,
) -> float | None:
    """The metric length of the translation from the road plane and the camera's mounting height.

    The pair's :func:`road_points` (or ``road``, when the caller has them already) are fitted
    with a plane by iteratively reweighted least squares. The plane's distance from the camera,
    in baseline units, against the known height gives the scale. This is the classic monocular
    scale of driving datasets; it does not depend on what the net learned of the scene, which
    (measured) is where the net's own scale goes wrong on a world it has not seen. Returns None
    when too few road points are found, or when the fitted plane tilts more than ``max_tilt``
    (about 14 degrees) from the camera's horizontal. ``models.road`` measures the same height
    where it holds exactly, under the car, once the car has driven there.

    Shape: p1, p2 (2, N) pixels; R (3, 3), t_unit (3,) of T_1_2; road (3, M).
    """
    P = road_points(p1, p2, intrinsics, R, t_unit, prior_speed_m, camera_height_m) if road is None else road
    return plane_scale(P, camera_height_m, min_points, max_tilt)


def plane_scale(P: np.ndarray, camera_height_m: float, min_points: int = 15, max_tilt: float = 0.25) -> float | None:
    """The step length at which road points ``P`` (3, M, baseline units) lie on a plane
    ``camera_height_m`` below the camera: :func:`ground_scale`'s fit, on points already picked."""
    scale = plane_scales(P, np.ones((1, P.shape[1]), dtype=bool), camera_height_m, min_points, max_tilt)[0]
    return float(scale) if np.isfinite(scale) else None


def plane_scales(
    X: np.ndarray, masks: np.ndarray, camera_height_m: float, min_points: int = 15, max_tilt: float = 0.25
) -> np.ndarray:
    """:func:`plane_scale` of each choice of road points at once: (K,), NaN where there is none.

    ``X`` (3, N) are points in baseline units and ``masks`` (K, N) bool the K choices of them
    (the bands of K prior step lengths, say). Each choice's plane ``y = a x + b z + h`` is
    fitted by five rounds of Cauchy-reweighted least squares, its weights' scale 1.4826 times
    the median absolute residual; a plane tilted more than ``max_tilt`` is not the road (a wall
    band at road height, or a degenerate fit). The K fits share their arithmetic: the loops'
    scale tries 25 bands of one pair, 4.9 ms one at a time and 2.1 ms together (BENCHMARKS §11g).
    """
    masks = np.asarray(masks, dtype=bool)
    out = np.full(len(masks), np.nan)
    counts = masks.sum(axis=1)
    rows = np.flatnonzero(counts >= min_points)
    if not len(rows):
        return out
    cols = masks[rows].any(axis=0)  # the points some choice takes (all finite: see road_mask)
    m, P = masks[rows][:, cols], X[:, cols]
    n = counts[rows]
    A = np.stack([P[0], P[2], np.ones(P.shape[1])], 1)  # (M, 3)
    y = P[1]
    outer = (A[:, :, None] * A[:, None, :]).reshape(-1, 9)  # each point's A^T A, (M, 9)
    Ay = A * y[:, None]
    w = m.astype(np.float64)
    mid_lo, mid_hi = (n - 1) // 2, n // 2  # the middle of each choice's sorted residuals
    pick = np.arange(len(rows))
    posed = None
    for _ in range(5):  # y = a x + b z + h, Cauchy-reweighted
        w2 = w * w
        lhs, rhs = (w2 @ outer).reshape(-1, 3, 3), w2 @ Ay
        if posed is None:  # a choice whose points nearly lie on one line (a wall band seen
            posed = np.linalg.cond(lhs) < 1e8  # edge-on) is solved as least squares of its rows
        coef = np.empty((len(rows), 3))
        if posed.any():
            coef[posed] = np.linalg.solve(lhs[posed], rhs[posed][..., None])[..., 0]
        for k in np.flatnonzero(~posed):
            coef[k] = np.linalg.lstsq(A * w[k][:, None], y * w[k], rcond=None)[0]
        r = y[None] - coef @ A.T  # (K, M)
        ranked = np.sort(np.where(m, np.abs(r), np.inf), axis=1)
        median = (ranked[pick, mid_lo] + ranked[pick, mid_hi]) / 2
        s = 1.4826 * median + 1e-12
        w = m / (1.0 + (r / (2.0 * s[:, None])) ** 2)
    a, b, h = coef.T
    with np.errstate(invalid="ignore", divide="ignore"):
        height_units = h / np.sqrt(1.0 + a * a + b * b)
        scale = camera_height_m / height_units
    good = (np.abs(a) <= max_tilt) & (np.abs(b) <= max_tilt) & np.isfinite(height_units) & (height_units > 0)
    out[rows[good]] = scale[good]
    return out


def settled_scale(
    X: np.ndarray,
    prior_speed_m: float,
    camera_height_m: float,
    rounds: int = 4,
    tol: float = 0.01,
    height_tolerance: float = 0.45,
    keep_within: float = 0.05,
) -> tuple[float | None, np.ndarray]:
    """The road-plane scale of the triangulated points ``X`` (3, N), settled at its own answer.

    :func:`ground_scale` takes for the road the points that land near the road's height at the
    prior step length, so a wrong prior picks a wrong band: at a prior 20 % long the band is
    centred about 0.3 m above the road, on the lower bodies of parked cars, and the plane
    through them confirms the long step. On the held-out route the net's prior runs 15-19 %
    long (median). So the points are picked again at the plane's own scale and the plane is
    fitted again, until the scale moves by less than ``tol``, at most ``rounds`` times: the
    scale is a fixed point of the fit. The later rounds pick with a band wider than the first
    (``height_tolerance``, of the height, either side): a narrow band settles on whatever
    surface it started on, a wide one lets the robust fit see the road beside it. On frames
    600-1499 of the held-out route (BENCHMARKS §3) the drive came out 1.7 % long at 0.15, 0.4 %
    long at 0.3, 0.4 % short at 0.45 and 1.0 % short at 0.6; in the lane beside the parked
    cars 3.5 % long picked once, then 3.5, 1.5, 1.1 and 0.8 % long.
    Settling is a check on the first pick, not a better fit of a right one: where the settled
    scale comes within ``keep_within`` of the first, the first stands, with its points. At the
    true scale the road's per-pair length depends on the band by a few per cent, one way on
    one world and the other way on another (BENCHMARKS §3), and on ``make demo``'s streets the
    wider band's answer, taken everywhere, cost the map 6 cm on average over six streets.
    Returns the scale (None when a round finds no road plane: a scale that does not hold at
    its own band is none) and the road points (3, M) of the round it comes from, in baseline
    units.
    """
    road = select_road(X, prior_speed_m, camera_height_m)
    scale = plane_scale(road, camera_height_m)
    first_scale, first_road = scale, road
    for _ in range(rounds):
        if scale is None:
            break
        again = select_road(X, scale, camera_height_m, height_tolerance)
        new = plane_scale(again, camera_height_m)
        done = new is not None and abs(new - scale) < tol * scale
        scale, road = new, again
        if done:
            break
    if scale is not None and first_scale is not None and abs(scale - first_scale) < keep_within * first_scale:
        return first_scale, first_road
    return scale, road


# the step lengths prior_free_scale tries: 0.1-10 m on a log grid, 21 % apart
FREE_PRIORS_M = np.geomspace(0.1, 10.0, 25)


def prior_free_scale(X: np.ndarray, camera_height_m: float) -> float | None:
    """The road-plane scale of the triangulated points ``X`` (3, N) with no prior step length.

    :func:`settled_scale` picks the road by where points land at a prior length and answers only
    near the truth; a loop or a relocalization has no prior, and a drive's net may be far off
    (another vehicle's camera). So the priors of :data:`FREE_PRIORS_M` are tried, all fitted at
    once (:func:`plane_scales`); those whose answer comes back within 20 % of the prior are fixed
    points, and their median, polished by one more pick, is the scale. None when no prior
    settles.
    """
    scales = plane_scales(X, road_mask(X, FREE_PRIORS_M, camera_height_m), camera_height_m)
    with np.errstate(invalid="ignore"):
        settled = scales[np.abs(scales - FREE_PRIORS_M) < 0.2 * FREE_PRIORS_M]
    if not len(settled):
        return None
    s0 = float(np.median(settled))
    s1 = plane_scale(select_road(X, s0, camera_height_m), camera_height_m)
    return s0 if s1 is None else float(s1)


__all__ = [
    "FIT_SCALE_PX",
    "REJECT_AFTER",
    "REJECT_PARALLAX_PX",
    "REJECT_SAMPSON_PX",
    "consistent_points",
    "essential_from_flow",
    "front_share",
    "ground_scale",
    "motion_from_essential",
    "moving_points",
    "plane_scale",
    "plane_scales",
    "prior_free_scale",
    "refine_essential",
    "road_mask",
    "road_points",
    "sampson_distances",
    "select_road",
    "settled_scale",
    "triangulate",
]
