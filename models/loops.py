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

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from models.data.kitti import Intrinsics
from models.epipolar import (
    consistent_points,
    motion_from_essential,
    prior_free_scale,
    refine_essential,
    triangulate,
)
from models.errors import ConfigError, ShapeError
from models.flow import forward_backward
from models.geometry import make_pose, rotation_angle, se3_inverse, so3_log
from models.reloc import LooseRelocConfig, PairMotion, match_statistics, two_view_pose
from models.unionfind import UnionFind
from models.views import common_view, same_camera, to_camera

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
    max_fb_px: float = 0.15  # the forward-backward round trip a correspondence must close within
    # ... and where fewer than min_points close within it, those within this (off at max_fb_px).
    # At 0.5 px 92 % of the held-out route's other-lane pairs keep 250 points, against 58 %
    # (BENCHMARKS §12b), but make demo's one-lane map went 0.37 -> 0.49 m with it, so the loop
    # closer keeps it off
    fallback_fb_px: float = 0.15
    # the flow back as well, to keep only correspondences that close the round trip; without
    # it only the forward flow is computed and MAGSAC and the robust fit alone reject outliers
    fb_check: bool = True
    min_inlier_share: float = 0.6
    max_baseline_m: float = 8.0
    max_rotation_deg: float = 30.0
    min_parallax_px: float = 0.4  # median flow below this: the same viewpoint, T = I
    essential_threshold_px: float = 0.5
    # MAGSAC's hypotheses from at most this many of the points (an even stride; None: all). On the
    # held-out route's revisit pairs the refined rotation was the same as from all of them, in
    # half the time (BENCHMARKS §12b); relocalization uses 500, the loop closer all of them
    essential_sample: int | None = None
    # where fewer than min_points correspondences close the round trip, the flow again on each
    # image's grey levels equalized (cv2.equalizeHist), so that two drives under other light
    # still match: on the held-out route's dusk, 180 of 200 pairs at the right place found
    # their motion equalized, against 20 as taken (BENCHMARKS §12i). Only then: equalized
    # everywhere, more of the other lane's pairs took the road's scale for their sideways
    # baseline, and its answers' median error went 0.51 -> 0.65 m. Relocalization does, and
    # the service's loop closer (ATDN_LOOP_EQUALIZE, on by default): without it a vehicle at
    # dusk never joined the day map of the held-out route (113.6 m), with it at 1.20 m, and
    # one drive's own loops lost nothing (BENCHMARKS §8.00000000000)
    equalize: bool = False
    # ... and the round trip the equalized images' correspondences must close within (at least
    # max_fb_px): their flow is noisier. Between a day frame and a dusk one of a small street,
    # 136-211 correspondences closed within 0.15 px and 512-841 within 0.5 (of 250 needed)
    equalized_fb_px: float = 0.5
    # the points no static point could be (models.epipolar.moving_points) left out of the fit;
    # off: on relocalization's pairs, which start from MAGSAC, it changed nothing (BENCHMARKS §3)
    reject_moving: bool = False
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
    # an edge placed by two keyframes' directions (two_view_verification), not by the road:
    # its translation is this many times less certain (other lane: 0.2 m median, the road 0.06)
    two_view_sigma_factor: float = 2.0
    # the second keyframe of a two-view verification: of the match's own session, this far
    # from it, looking the same way within this
    two_view_min_separation_m: float = 1.0
    two_view_max_separation_m: float = 10.0
    two_view_max_axis_deg: float = 30.0
    two_view_min_angle_deg: float = 10.0

    def __post_init__(self) -> None:
        if (
            self.candidates < 1
            or self.max_verify < 1
            or self.consistency < 1
            or self.window < 1
            or (self.essential_sample is not None and self.essential_sample < 8)
        ):
            raise ConfigError(f"invalid LoopConfig {self}")

    def edge_sigmas(self, baseline_m: float, two_view: bool = False) -> np.ndarray:
        """(6,) standard deviations of an accepted edge: rotation (rad) x3, translation (m) x3."""
        t = self.sigma_translation_m + self.sigma_translation_frac * baseline_m
        if two_view:
            t *= self.two_view_sigma_factor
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
    # the motion up to scale, (R (3, 3), t_unit (3,)) of T_a_b, wherever the essential
    # matrix was fitted, accepted or not (t_unit None: the same viewpoint)
    motion: tuple[np.ndarray, np.ndarray | None] | None = None


def verify_relative_pose(
    flow: FlowFn,
    image_a: np.ndarray,
    image_b: np.ndarray,
    intrinsics: Intrinsics,
    camera_height_m: float,
    conf: LoopConfig,
    intrinsics_b: Intrinsics | None = None,
    equalized: bool = False,
) -> Verification:
    """The metric relative pose T_a_b between two keyframe images, or why there is none.

    ``intrinsics`` and ``camera_height_m`` are camera a's (the road plane is fitted in its
    frame); ``intrinsics_b`` is camera b's when another vehicle's camera took image b. Both
    images are then resampled to the field of view both cameras see
    (:func:`models.views.common_view`) before the flow, and the geometry runs in that one
    camera: the pose does not change with the intrinsics. DIS does not follow a change of
    focal length: between a 60-degree lens and KITTI's 81 degrees (a zoom of 1.35) it found
    too few consistent correspondences on 30 pairs of 30 (BENCHMARKS §8, a thirteenth session).
    Cameras that differ by less than :func:`models.views.same_camera`'s tolerance have image
    b's pixels re-expressed in camera a's intrinsics (``K_a K_b⁻¹``, exact for pinhole cameras).

    Shape: images (H, W, 3) uint8 at the flow's resolution; intrinsics at that size.
    """
    import cv2

    if image_a.shape != image_b.shape or image_a.ndim != 3:
        raise ShapeError(f"verify_relative_pose: images {image_a.shape} and {image_b.shape} must be one (H, W, 3)")
    if intrinsics_b is not None and not same_camera(intrinsics_b, intrinsics):
        view = common_view(intrinsics, intrinsics_b)
        image_a = to_camera(image_a[None], intrinsics, view)[0]
        image_b = to_camera(image_b[None], intrinsics_b, view)[0]
        intrinsics, intrinsics_b = view, None
    # with conf.equalize, ``equalized`` goes straight to the equalized greys: a caller that saw
    # an earlier pair of the same two drives need them (a query's next places)
    equalized = conf.equalize and equalized
    if not equalized:
        p1, p2 = _correspondences(flow, image_a, image_b, conf)
        equalized = conf.equalize and p1.shape[1] < conf.min_points
    if equalized:
        loose = dataclasses.replace(conf, max_fb_px=max(conf.max_fb_px, conf.equalized_fb_px))
        p1, p2 = _correspondences(flow, equalized_grey(image_a), equalized_grey(image_b), loose)
    if intrinsics_b is not None and intrinsics_b != intrinsics:
        H = intrinsics.K @ np.linalg.inv(intrinsics_b.K)
        q = H @ np.vstack([p2, np.ones(p2.shape[1])])
        p2 = q[:2] / q[2]
    n = int(p1.shape[1])
    stats: dict[str, float] = {"points": float(n), "equalized": float(equalized)}
    if n < conf.min_points:
        return Verification(False, "too few consistent correspondences", None, stats)
    parallax = float(np.median(np.linalg.norm(p2 - p1, axis=0)))
    stats["parallax_px"] = parallax
    if parallax < conf.min_parallax_px:
        stats.update(inlier_share=1.0, baseline_m=0.0, rotation_deg=0.0)
        return Verification(True, "same viewpoint", np.eye(4), stats, (np.eye(3), None))
    K = intrinsics.K
    # MAGSAC on an even sample finds the basin; the robust fit below takes every point
    step = 1 if conf.essential_sample is None else max(1, -(-n // conf.essential_sample))
    s1, s2 = np.ascontiguousarray(p1[:, ::step].T), np.ascontiguousarray(p2[:, ::step].T)
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(s1, s2, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=conf.essential_threshold_px)
    if E is None or E.shape != (3, 3):
        return Verification(False, "no essential matrix", None, stats)
    inliers = mask.ravel() > 0
    R12, t12, front = motion_from_essential(E, s1[inliers].T, s2[inliers].T, intrinsics)
    refined = refine_essential(
        p1, p2, intrinsics, np.concatenate([t12, so3_log(R12)]), reject_moving=conf.reject_moving
    )
    if refined is None:
        return Verification(False, "essential refinement failed", None, stats)
    R, t_unit, share = refined
    stats["inlier_share"] = share
    stats["magsac_inlier_share"] = float(front.sum() / len(s1))  # MAGSAC's inliers in front of both cameras
    if share < conf.min_inlier_share:
        return Verification(False, "too few inliers", None, stats)
    rot = float(np.degrees(rotation_angle(R)))
    stats["rotation_deg"] = rot
    if rot > conf.max_rotation_deg:
        return Verification(False, "implausible rotation", None, stats)
    motion = (R, t_unit)
    scale = _metric_scale(p1, p2, intrinsics, R, t_unit, camera_height_m)
    if scale is None:
        return Verification(False, NO_ROAD, None, stats, motion)
    stats["baseline_m"] = scale
    if scale > conf.max_baseline_m:
        return Verification(False, "implausible baseline", None, stats, motion)
    return Verification(True, "ok", make_pose(R, t_unit * scale), stats, motion)


def _correspondences(
    flow: FlowFn, image_a: np.ndarray, image_b: np.ndarray, conf: LoopConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The flow's correspondences (2, N) each way between two images that close its round
    trip (or all of the forward flow's, without ``fb_check``)."""
    if conf.fb_check:
        fwd, bwd = (f[0] for f in forward_backward(flow, image_a[None], image_b[None]))
    else:
        fwd, bwd = flow(image_a[None], image_b[None])[0], None
    p1, p2 = consistent_points(fwd, bwd, step=4, max_fb_px=conf.max_fb_px)
    if bwd is not None and p1.shape[1] < conf.min_points and conf.fallback_fb_px > conf.max_fb_px:
        p1, p2 = consistent_points(fwd, bwd, step=4, max_fb_px=conf.fallback_fb_px)
    return p1, p2


NO_ROAD = "no road plane for the metric scale"


def equalized_grey(image: np.ndarray) -> np.ndarray:
    """An RGB image (H, W, 3) uint8 as grey (H, W) with its histogram equalized: the flow then
    compares the two images' ranks of brightness, which a change of light moves far less than
    the levels themselves."""
    import cv2

    return cv2.equalizeHist(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))


# relocalization's pairs: a keyframe and a query from anywhere near it, often another lane, so
# the round trip may be looser than a loop's (0.15 px): at 0.5 px, 92 % of the held-out route's
# other-lane pairs keep 250 points, against 58 % (BENCHMARKS §12b); a query waits for its
# answer, so MAGSAC works on 500 of the points; and it may come under other light than the
# map's, so a pair that finds too few correspondences tries again on equalized images
RELOC_PAIR_CONFIG = LoopConfig(max_fb_px=0.5, essential_sample=500, equalize=True)


def session_neighbour(table: KeyframeTable, poses: np.ndarray, row: int, conf: LoopConfig) -> int | None:
    """The row of a keyframe of ``row``'s own session that sees its place from elsewhere: the
    nearest in frame index that is ``two_view_min/max_separation_m`` away from it and looks the
    same way within ``two_view_max_axis_deg``; None when none is. ``poses`` (N, 4, 4) are the
    table's (one session's poses share a frame, whether or not it is aligned)."""
    same = np.flatnonzero((table.sessions == table.sessions[row]) & (np.arange(len(table.ids)) != row))
    if not len(same):
        return None
    gap = np.linalg.norm(poses[same, :3, 3] - poses[row, :3, 3], axis=1)
    cos_axis = np.clip(poses[same, :3, 2] @ poses[row, :3, 2], -1.0, 1.0)
    ok = (
        (gap >= conf.two_view_min_separation_m)
        & (gap <= conf.two_view_max_separation_m)
        & (np.degrees(np.arccos(cos_axis)) <= conf.two_view_max_axis_deg)
    )
    if not ok.any():
        return None
    near = same[ok]
    return int(near[np.argmin(np.abs(table.frame_index[near] - table.frame_index[row]))])


def two_view_verification(v_a: Verification, v_n: Verification, T_a_n: np.ndarray, conf: LoopConfig) -> Verification:
    """Keyframe a's verification of b that found the motion but no road for its scale, placed
    by a second keyframe n of a's own session (``T_a_n``, metric, from the map): b's centre is
    where the directions from a and from n meet (``models.reloc.two_view_pose``). That is what
    a pair a lane apart needs: its baseline is sideways, and the road under a sideways baseline
    is seldom found (2 % of the held-out route's other-lane pairs, BENCHMARKS §12b)."""
    stats = {**v_a.stats, "two_view": 1.0}
    if v_a.reason != NO_ROAD or v_a.motion is None:
        return v_a
    R, t_unit = v_a.motion
    t_n = None if v_n.motion is None else v_n.motion[1]
    if t_unit is None:
        return v_a
    if t_n is None:
        return Verification(False, f"two-view: the second keyframe's pair failed ({v_n.reason})", None, stats)
    T = two_view_pose((R, t_unit), t_n, T_a_n, conf.two_view_min_angle_deg)
    if T is None:
        return Verification(False, "two-view: the rays do not meet", None, stats, v_a.motion)
    baseline = float(np.linalg.norm(T[:3, 3]))
    stats["baseline_m"] = baseline
    if baseline > conf.max_baseline_m:
        return Verification(False, "implausible baseline", None, stats, v_a.motion)
    return Verification(True, "ok (two-view)", T, stats, v_a.motion)


def pair_motion(
    flow: FlowFn,
    kf_image: np.ndarray,
    query_image: np.ndarray,
    kf_intrinsics: Intrinsics,
    kf_camera_height_m: float,
    query_intrinsics: Intrinsics | None = None,
    conf: LoopConfig = RELOC_PAIR_CONFIG,
    equalized: bool = False,
) -> PairMotion:
    """What a keyframe and a query show of T_kf_query, for ``relocalize_loose``'s refinement.

    The loop verification's geometry (:func:`verify_relative_pose`: flow both ways, MAGSAC from
    scratch, the robust fit, the road under the keyframe's camera for the scale), which needs
    no guess of the motion, so that a query from another lane or another vehicle is measured
    as well as one from the same track. Metric where the verification accepts; the rotation
    and direction where only the scale or the baseline's plausibility failed; nothing else.
    ``support`` counts the correspondences that fit the motion found. ``equalized`` goes
    straight to the equalized images (``conf.equalize``), and the answer's ``equalized`` says
    that its correspondences came from them.
    """
    v = verify_relative_pose(
        flow,
        kf_image,
        query_image,
        kf_intrinsics,
        kf_camera_height_m,
        conf,
        intrinsics_b=query_intrinsics,
        equalized=equalized,
    )
    # the consistent correspondences the fitted motion keeps: what ranks the places a query's
    # candidates are (models.reloc, "Places checked by their geometry")
    support = round(v.stats.get("points", 0.0) * v.stats.get("inlier_share", 0.0))
    # the equalized images found enough correspondences, where those as taken did not (or
    # were not tried)
    eq = bool(v.stats.get("equalized", 0.0)) and v.stats.get("points", 0.0) >= conf.min_points
    if v.accepted:
        return PairMotion(T=v.T_a_b, reason=v.reason, support=support, equalized=eq)
    if v.motion is not None:
        return PairMotion(R=v.motion[0], t_unit=v.motion[1], reason=v.reason, support=support, equalized=eq)
    return PairMotion(reason=v.reason, equalized=eq)


def _metric_scale(
    p1: np.ndarray, p2: np.ndarray, intrinsics: Intrinsics, R: np.ndarray, t_unit: np.ndarray, height: float
) -> float | None:
    """The road-plane scale of a pair with no prior step length (a loop has none):
    :func:`models.epipolar.prior_free_scale` of its triangulated correspondences."""
    return prior_free_scale(triangulate(p1, p2, intrinsics, R, t_unit), height)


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

    def edge_sigmas(self, conf: LoopConfig) -> np.ndarray:
        """(6,) its edge's standard deviations: by its baseline, wider where two keyframes placed it."""
        baseline = float(np.linalg.norm(self.T_match_query[:3, 3]))
        return conf.edge_sigmas(baseline, two_view=bool(self.stats.get("two_view")))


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
    "RELOC_PAIR_CONFIG",
    "Candidate",
    "KeyframeTable",
    "LoopConfig",
    "LoopHypothesis",
    "Verification",
    "consistent_groups",
    "hypotheses_agree",
    "pair_motion",
    "place_candidates",
    "session_neighbour",
    "two_view_verification",
    "verify_relative_pose",
]
