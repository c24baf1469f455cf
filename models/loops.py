"""Loop closure over the mapping embeddings: candidates, geometric verification, consistency.

The paper names loop closure as future work (§5); this follows the stages of ORB-SLAM2's
``LoopClosing`` with the ATDN machinery in place of bags of words:

1. **Candidates** (:func:`place_candidates`): the keyframe's nearest neighbours in embedding
   space, leaving out its own temporal neighbourhood (a drive is always "near" where it just
   was), then the Fig. 6 outlier test of the relocalizer against the other places of the best
   match's component (positions of unaligned sessions are not comparable, so only keyframes
   in the best match's frame count as "other places").
2. **Verification** (:func:`verify_relative_pose`): forward-backward consistent DIS flow
   between the two images, the essential matrix by MAGSAC++ polished by the robust Sampson
   fit of ``models.vo``, and metric scale from the road plane and the camera height. Each
   check has its own rejection reason: too few consistent correspondences, too few inliers,
   no road for the scale, an implausible baseline or rotation.
3. **Temporal consistency** (:func:`consistent_groups`): a verified match is a hypothesis
   about where the query keyframe is in the matched keyframe's frame. Hypotheses of nearby
   keyframes of one drive against one other drive must agree with that drive's own VO
   between them; only a group of ``consistency`` mutually agreeing hypotheses is accepted, so
   one look-alike place cannot close a loop.

Precision matters more than recall here: a false loop bends a whole map, a missed one only
leaves its drift, and the pose graph's robust kernel is the last line, not the first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from models.data.kitti import Intrinsics
from models.epipolar import consistent_points, ground_scale, refine_essential
from models.errors import ConfigError, ShapeError
from models.geometry import make_pose, rotation_angle, se3_inverse, so3_log
from models.reloc import LooseRelocConfig, match_statistics
from models.unionfind import UnionFind

FlowFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class LoopConfig:
    """Thresholds of the three stages; the defaults favour precision over recall."""

    candidates: int = 10  # nearest keyframes asked of the index
    min_frame_gap: int = 100  # a same-session candidate must be this many frames away
    max_verify: int = 2  # candidates verified per keyframe (distinct places)
    outlier: LooseRelocConfig = field(default_factory=LooseRelocConfig)
    # verification
    min_points: int = 250  # forward-backward consistent correspondences (grid step 4 at 416x128)
    min_inlier_share: float = 0.6
    max_baseline_m: float = 8.0
    max_rotation_deg: float = 30.0
    min_parallax_px: float = 0.4  # median flow below this: the same viewpoint, T = I
    essential_threshold_px: float = 0.5
    # temporal consistency
    consistency: int = 3  # agreeing hypotheses of distinct query keyframes
    window: int = 4  # keyframes of the query drive within which hypotheses are compared
    agree_translation_m: float = 0.75
    agree_translation_frac: float = 0.05  # plus this share of the distance between the two queries
    agree_rotation_deg: float = 1.5
    # the information of an accepted edge
    sigma_rotation_rad: float = 0.005
    sigma_translation_m: float = 0.1
    sigma_translation_frac: float = 0.03  # plus this share of the baseline

    def __post_init__(self) -> None:
        if self.candidates < 1 or self.max_verify < 1 or self.consistency < 1 or self.window < 1:
            raise ConfigError(f"invalid LoopConfig {self}")

    def edge_sigmas(self, baseline_m: float) -> np.ndarray:
        """(6,) standard deviations of an accepted edge: rotation (rad) x3, translation (m) x3."""
        t = self.sigma_translation_m + self.sigma_translation_frac * baseline_m
        return np.array([self.sigma_rotation_rad] * 3 + [t] * 3)


# --------------------------------------------------------------------------- 1. candidates


@dataclass(frozen=True)
class KeyframeTable:
    """The map's keyframes as the loop closer sees them, in id order.

    Shape: ``ids`` (N,) int64 ascending; ``sessions`` (N,); ``frame_index`` (N,);
    ``component`` (N,) the connected component (sessions joined by accepted edges) of each;
    ``positions`` (N, 3) map-frame camera centres (comparable within a component only).
    """

    ids: np.ndarray
    sessions: np.ndarray
    frame_index: np.ndarray
    component: np.ndarray
    positions: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.ids)
        for name in ("sessions", "frame_index", "component"):
            if getattr(self, name).shape != (n,):
                raise ShapeError(f"KeyframeTable.{name}: expected ({n},), got {getattr(self, name).shape}")
        if self.positions.shape != (n, 3):
            raise ShapeError(f"KeyframeTable.positions: expected ({n}, 3), got {self.positions.shape}")

    def rows(self, ids: np.ndarray) -> np.ndarray:
        r = np.searchsorted(self.ids, ids)
        ok = (r < len(self.ids)) & (self.ids[np.minimum(r, len(self.ids) - 1)] == ids)
        return np.where(ok, r, -1)


@dataclass(frozen=True)
class Candidate:
    keyframe_id: int
    distance: float
    confidence: float


def place_candidates(
    *,
    query_id: int,
    query_session: int,
    query_frame: int,
    table: KeyframeTable,
    distances: np.ndarray,
    conf: LoopConfig,
) -> list[Candidate]:
    """Keyframes worth verifying against the query, best first (at most ``conf.max_verify``).

    ``distances`` (N,) are the query's embedding distances to every keyframe of ``table``
    (in its order). Keyframes with id >= ``query_id`` are left out (the newer keyframe of a
    pair does the matching), and so are the query's own temporal neighbours. The best is then
    put to the Fig. 6 test against the far keyframes of its own component; candidates after it
    must be distinct places (more than ``outlier.far_m / 2`` from those already taken).
    """
    if distances.shape != table.ids.shape:
        raise ShapeError(f"place_candidates: distances {distances.shape} vs {table.ids.shape} keyframes")
    near_in_time = (table.sessions == query_session) & (np.abs(table.frame_index - query_frame) < conf.min_frame_gap)
    eligible = (table.ids < query_id) & ~near_in_time
    if not eligible.any():
        return []
    order = np.argsort(np.where(eligible, distances, np.inf))[: conf.candidates]
    order = order[eligible[order]]
    out: list[Candidate] = []
    taken: list[np.ndarray] = []
    for r in order:
        comp = table.component[r]
        pos = table.positions[r]
        if any(np.linalg.norm(pos - p) < conf.outlier.far_m / 2 for p in taken):
            continue
        # other places: same component (comparable positions), not the query's own neighbourhood
        same = (table.component == comp) & ~near_in_time & (table.ids != query_id)
        confidence, _, _ = match_statistics(
            float(distances[r]), pos, distances[same], table.positions[same], conf.outlier
        )
        if confidence < 0.5:
            if not out:
                return []  # the best match does not stand out: no candidate at all
            continue
        out.append(Candidate(int(table.ids[r]), float(distances[r]), float(confidence)))
        taken.append(pos)
        if len(out) >= conf.max_verify:
            break
    return out


# --------------------------------------------------------------------------- 2. verification


@dataclass(frozen=True)
class Verification:
    """The outcome of one geometric check: ``T_a_b`` (4, 4) when accepted, and its figures."""

    accepted: bool
    reason: str
    T_a_b: np.ndarray | None
    stats: dict[str, float]


def verify_relative_pose(
    flow: FlowFn,
    image_a: np.ndarray,
    image_b: np.ndarray,
    intrinsics: Intrinsics,
    camera_height_m: float,
    conf: LoopConfig,
    intrinsics_b: Intrinsics | None = None,
) -> Verification:
    """The metric relative pose T_a_b between two keyframe images, or why there is none.

    ``intrinsics`` and ``camera_height_m`` are camera a's (the road plane is fitted in its
    frame); ``intrinsics_b`` is camera b's when another vehicle's camera took image b: its
    pixels are then re-expressed in camera a's intrinsics (``K_a K_b⁻¹``, exact for pinhole
    cameras), so one calibrated geometry serves both.

    Shape: images (H, W, 3) uint8 at the flow's resolution; intrinsics at that size.
    """
    import cv2

    if image_a.shape != image_b.shape or image_a.ndim != 3:
        raise ShapeError(f"verify_relative_pose: images {image_a.shape} and {image_b.shape} must be one (H, W, 3)")
    fwd = flow(image_a[None], image_b[None])[0]
    bwd = flow(image_b[None], image_a[None])[0]
    p1, p2 = consistent_points(fwd, bwd, step=4)
    if intrinsics_b is not None and intrinsics_b != intrinsics:
        H = intrinsics.K @ np.linalg.inv(intrinsics_b.K)
        q = H @ np.vstack([p2, np.ones(p2.shape[1])])
        p2 = q[:2] / q[2]
    n = int(p1.shape[1])
    stats: dict[str, float] = {"points": float(n)}
    if n < conf.min_points:
        return Verification(False, "too few consistent correspondences", None, stats)
    parallax = float(np.median(np.linalg.norm(p2 - p1, axis=0)))
    stats["parallax_px"] = parallax
    if parallax < conf.min_parallax_px:
        stats.update(inlier_share=1.0, baseline_m=0.0, rotation_deg=0.0)
        return Verification(True, "same viewpoint", np.eye(4), stats)
    K = intrinsics.K
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(
        p1.T, p2.T, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=conf.essential_threshold_px
    )
    if E is None or E.shape != (3, 3):
        return Verification(False, "no essential matrix", None, stats)
    _, R21, t21, mask2 = cv2.recoverPose(E, p1.T, p2.T, K, mask=mask.copy())
    R12, t12 = R21.T, -R21.T @ t21.ravel()
    refined = refine_essential(p1, p2, intrinsics, np.concatenate([t12, so3_log(R12)]))
    if refined is None:
        return Verification(False, "essential refinement failed", None, stats)
    R, t_unit, share = refined
    stats["inlier_share"] = share
    stats["magsac_inlier_share"] = float((mask2 > 0).mean())
    if share < conf.min_inlier_share:
        return Verification(False, "too few inliers", None, stats)
    scale = _metric_scale(p1, p2, intrinsics, R, t_unit, camera_height_m)
    if scale is None:
        return Verification(False, "no road plane for the metric scale", None, stats)
    T = make_pose(R, t_unit * scale)
    rot = float(np.degrees(rotation_angle(R)))
    stats.update(baseline_m=scale, rotation_deg=rot)
    if scale > conf.max_baseline_m:
        return Verification(False, "implausible baseline", None, stats)
    if rot > conf.max_rotation_deg:
        return Verification(False, "implausible rotation", None, stats)
    return Verification(True, "ok", T, stats)


def _metric_scale(
    p1: np.ndarray, p2: np.ndarray, intrinsics: Intrinsics, R: np.ndarray, t_unit: np.ndarray, height: float
) -> float | None:
    """The road-plane scale with no prior step length: the fixed points of ``ground_scale``.

    ``ground_scale`` picks road points by where they land at a prior step length, and answers
    only near the truth; a loop has no prior. So priors on a log grid (0.1-10 m, 21 % apart)
    are tried, those whose answer comes back within 20 % of the prior are fixed points, and
    their median, polished by one more round, is the scale. None when no prior settles.
    """
    settled = []
    for prior in np.geomspace(0.1, 10.0, 25):
        s = ground_scale(p1, p2, intrinsics, R, t_unit, float(prior), height)
        if s is not None and abs(s - prior) < 0.2 * prior:
            settled.append(s)
    if not settled:
        return None
    s0 = float(np.median(settled))
    s1 = ground_scale(p1, p2, intrinsics, R, t_unit, s0, height)
    return s0 if s1 is None else float(s1)


# --------------------------------------------------------------------------- 3. temporal consistency


@dataclass(frozen=True)
class LoopHypothesis:
    """A verified match: query keyframe ``query_id`` seen from keyframe ``match_id``.

    ``T_match_query`` (4, 4) is the verified relative pose; ``predicted`` (4, 4) the query's
    pose it implies in the match's frame (the match's current pose times ``T_match_query``);
    ``query_raw`` (4, 4) the query's raw VO pose in its own session frame; ``query_ordinal`` the
    query's position among its session's keyframes.
    """

    query_id: int
    query_session: int
    query_ordinal: int
    match_id: int
    match_session: int
    T_match_query: np.ndarray
    predicted: np.ndarray
    query_raw: np.ndarray
    stats: dict[str, float] = field(default_factory=dict)


def hypotheses_agree(a: LoopHypothesis, b: LoopHypothesis, conf: LoopConfig) -> bool:
    """Do two hypotheses place their queries as the query drive's own VO does?"""
    if a.query_session != b.query_session or a.match_session != b.match_session or a.query_id == b.query_id:
        return False
    if abs(a.query_ordinal - b.query_ordinal) > conf.window:
        return False
    via_loop = se3_inverse(a.predicted) @ b.predicted
    via_vo = se3_inverse(a.query_raw) @ b.query_raw
    diff = se3_inverse(via_vo) @ via_loop
    dist = float(np.linalg.norm(via_vo[:3, 3]))
    dt = float(np.linalg.norm(diff[:3, 3]))
    dr = float(np.degrees(rotation_angle(diff[:3, :3])))
    return dt <= conf.agree_translation_m + conf.agree_translation_frac * dist and dr <= conf.agree_rotation_deg


def consistent_groups(hypotheses: Sequence[LoopHypothesis], conf: LoopConfig) -> list[list[int]]:
    """Groups (indices into ``hypotheses``) of mutually supporting hypotheses with at least
    ``conf.consistency`` distinct query keyframes; a hypothesis in no such group is unconfirmed.

    Two hypotheses support each other when :func:`hypotheses_agree`; groups are the connected
    components of that relation (union-find), so a run along a revisited street forms one group
    even when its ends are further apart than the window.
    """
    n = len(hypotheses)
    uf = UnionFind(range(n))
    for i in range(n):
        for j in range(i + 1, n):
            if hypotheses_agree(hypotheses[i], hypotheses[j], conf):
                uf.union(i, j)
    groups = uf.groups()
    return [g for g in groups if len({hypotheses[i].query_id for i in g}) >= conf.consistency and len(g) >= 2]


__all__ = [
    "Candidate",
    "KeyframeTable",
    "LoopConfig",
    "LoopHypothesis",
    "Verification",
    "consistent_groups",
    "hypotheses_agree",
    "place_candidates",
    "verify_relative_pose",
]
