"""Pose-graph optimisation over the keyframe map, with GTSAM.

The graph
---------
* **Nodes** are keyframes, keyed by their keyframe id (an int >= 0). Each holds a pose
  ``T_world_camera`` (a GTSAM ``Pose3``) in the KITTI camera convention (x right, y down,
  z forward), initialised from whatever the caller has: dead-reckoned VO, or the map.
* **Odometry edges** come from VO between consecutive keyframes of one session. They are
  many, individually good, and drift together, so they stay Gaussian; their sigmas grow
  with the distance travelled (:func:`odometry_sigmas`).
* **Loop edges** (a keyframe recognised against an older one of the same session) and
  **inter-session edges** (against another session's keyframe) are few and sometimes
  wrong: place recognition confuses look-alike streets. They go under a robust kernel,
  and after the solve every such edge whose whitened squared error still exceeds
  ``outlier_chi2`` is reported, so the caller can drop or re-verify it.
* **The gauge.** Relative measurements fix the graph only up to a rigid motion (a
  similarity in Sim(3)), per connected component. Each ``anchor`` gets a tight prior at its
  initial pose, so the solution sits where the map already is; every connected component
  needs one, and this module says which does not rather than let the solver fail.

Every edge measures ``T_source_target = inv(T_world_source) @ T_world_target`` with the
error ``Log(measured⁻¹ · inv(T_source) · T_target)`` of GTSAM's ``BetweenFactorPose3``.
GTSAM orders the Pose3 tangent rotation first, so ``sigmas`` are
``[rot_x, rot_y, rot_z (rad), t_x, t_y, t_z (m)]`` in the source camera's axes.

Sim(3) nodes (monocular scale drift)
------------------------------------
Monocular VO cannot observe scale, and the scale it settles on drifts along a drive; a
loop closed with rigid edges alone then has to bend the path to absorb a length error.
ORB-SLAM's essential graph (Mur-Artal et al., T-RO 2015, §VI-D; Strasdat et al., RSS
2010) gives every keyframe a Sim(3) pose so the correction can also rescale the path.
With ``similarity=True`` node *i* is the similarity ``A_i = [σ_i R_i, c_i; 0, 1]`` that maps
camera *i*'s *local VO units* into the metric world: ``R_i`` and the camera centre ``c_i``
are its metric pose and ``σ_i`` is metres per VO unit at that keyframe (1 at the start).

* An odometry edge is a ``BetweenFactorSimilarity3`` that measures
  ``A_i⁻¹ A_j = [(σ_j/σ_i) R_ij, R_iᵀ(c_j - c_i)/σ_i]``: the VO translation in the local units
  of node *i* and a scale ratio of 1 with sigma ``scale_sigma`` (how far the scale may drift
  per edge).
* A loop or inter-session edge is metric (it comes from one relocalisation, not from a
  chain of drifting estimates), so it constrains the metric poses ``(R_i, c_i)`` directly,
  exactly as the Pose3 factor does, and leaves ``σ`` to the odometry. A Sim(3) between
  factor cannot say this: its translation is always in the units of one end.
* The result pose is the metric part, ``T_world_camera = [R_i, c_i]``, and ``scales[i]`` is
  ``σ_i``. In GTSAM's own parametrisation, ``Similarity3(R, t, s)`` is the map
  ``p -> s (R p + t)``, so ``σ = s`` and ``c = s t``.

The Sim(3) graph has one more degree of freedom per node and only the loops to observe
it; whether it beats Pose3 on a drive is measured, not assumed (see the tests).

Solving with outliers
---------------------
Drift puts a true loop hundreds of sigmas away at the initial guess, as far as a false
one, so a redescending kernel applied once from there cannot tell them apart:

* ``"cauchy"`` is graduated (Black and Rangarajan, IJCV 1996): Levenberg–Marquardt is
  warm-started with the kernel width narrowing from the largest loop residual down to
  ``robust_k``. Started at ``robust_k``, it stalls with true loops ignored.
* ``"huber"`` is convex in the residual and needs no schedule, but a false loop keeps a
  bounded pull on the map.
* ``"gnc"`` is GTSAM's graduated non-convexity with the truncated least-squares loss
  (Yang et al., RA-L 2020), truncated at ``outlier_chi2``, with the odometry and anchors as
  known inliers, seeded by a Huber solve (see :func:`optimise_pose_graph` for why).
* ``"none"`` is plain least squares, the reference when every loop is known to be right.

The incremental :class:`IncrementalPoseGraph` runs the same Pose3 graph through iSAM2
(Kaess et al., IJRR 2012), one update per batch of new keyframes, so its answer and its
cost can be compared with the batch :func:`optimise_pose_graph`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from models.errors import ConfigError, ShapeError
from models.unionfind import UnionFind

EDGE_KINDS = ("odometry", "loop", "inter_session")
ROBUST_KERNELS = ("cauchy", "huber", "gnc", "none")
# the edges that place recognition proposes, and that may be wrong
_ROBUST_EDGE_KINDS = frozenset({"loop", "inter_session"})
# a rotation block further than this from orthonormal is not a rigid pose
_RIGID_TOL = 1e-4
# graduated Cauchy narrows the kernel by this factor per solve
_ANNEAL_FACTOR = 4.0

_ErrorFunction = Callable[[gtsam.CustomFactor, gtsam.Values, list[np.ndarray] | None], np.ndarray]


def _check_pose(T: Any, name: str) -> np.ndarray:
    """A (4, 4) rigid pose as float64, its rotation snapped onto SO(3).

    Poses that went through float32 (storage, a network) are a little off orthonormal, and
    GTSAM's ``Rot3`` would take such a matrix as it is; anything further off than
    ``_RIGID_TOL`` is not a pose at all.
    """
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ShapeError(f"{name}: expected a (4, 4) pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ConfigError(f"{name}: pose has non-finite entries")
    R = T[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > _RIGID_TOL
        or np.linalg.det(R) <= 0
        or np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > _RIGID_TOL
    ):
        raise ConfigError(f"{name}: not a rigid transform (rotation not orthonormal or last row not [0, 0, 0, 1])")
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


@dataclass(frozen=True, eq=False)
class GraphEdge:
    """One relative-pose measurement between two keyframes (node keys are keyframe ids, ints >= 0).

    ``T_source_target`` is the pose of the target in the source's frame,
    ``inv(T_world_source) @ T_world_target``; ``sigmas`` are its standard deviations in GTSAM's
    Pose3 tangent order, ``[rot_x, rot_y, rot_z (rad), t_x, t_y, t_z (m)]``.

    Shape:
        T_source_target: (4, 4)
        sigmas: (6,)
    """

    kind: str
    source: int
    target: int
    T_source_target: np.ndarray
    sigmas: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in EDGE_KINDS:
            raise ConfigError(f"edge kind must be one of {EDGE_KINDS}, got {self.kind!r}")
        for end in ("source", "target"):
            key = getattr(self, end)
            if isinstance(key, bool) or not isinstance(key, int | np.integer) or key < 0:
                raise ConfigError(f"edge {end} must be a keyframe id (int >= 0), got {key!r}")
            object.__setattr__(self, end, int(key))
        if self.source == self.target:
            raise ConfigError(f"edge relates node {self.source} to itself")
        object.__setattr__(self, "T_source_target", _check_pose(self.T_source_target, "edge T_source_target"))
        sigmas = np.asarray(self.sigmas, dtype=np.float64)
        if sigmas.shape != (6,):
            raise ShapeError(f"edge sigmas: expected shape (6,), got {sigmas.shape}")
        if not np.all(np.isfinite(sigmas)) or np.any(sigmas <= 0):
            raise ConfigError(f"edge sigmas must be finite and positive, got {sigmas}")
        object.__setattr__(self, "sigmas", sigmas)


@dataclass(frozen=True)
class PoseGraphConfig:
    """How the graph is built and solved; see the module docstring for the model."""

    # "cauchy" | "huber" | "gnc" (GNC with TLS via GncLMOptimizer) | "none"; applied to loop
    # and inter_session edges only, odometry stays Gaussian
    robust_kernel: str = "cauchy"
    # kernel width of Cauchy/Huber in whitened (sigma) units, on the norm of the whole
    # whitened residual; GNC's truncation point is outlier_chi2 instead
    robust_k: float = 1.0
    # Sim(3) nodes (BetweenFactorSimilarity3, scale per node) instead of Pose3
    similarity: bool = False
    # Sim(3) only: sigma of the log-scale ratio in each odometry edge (scale drift per edge)
    scale_sigma: float = 0.01
    # the prior that fixes each anchor node (gauge), on every tangent coordinate
    anchor_sigma: float = 1e-6
    max_iterations: int = 100
    relative_error_tol: float = 1e-6
    # after optimisation, a loop/inter_session edge whose whitened squared error exceeds
    # this is reported as an outlier (16 is about chi2(6) at p = 0.99)
    outlier_chi2: float = 16.0

    def __post_init__(self) -> None:
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ConfigError(f"robust_kernel must be one of {ROBUST_KERNELS}, got {self.robust_kernel!r}")
        for name in ("robust_k", "scale_sigma", "anchor_sigma", "relative_error_tol", "outlier_chi2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be finite and positive, got {value}")
        if self.max_iterations < 1:
            raise ConfigError(f"max_iterations must be >= 1, got {self.max_iterations}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PoseGraphConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ConfigError(f"unknown PoseGraphConfig fields {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class PoseGraphResult:
    """The solved graph.

    ``poses`` are rigid and metric; for Sim(3) nodes they are ``[R_i, c_i]`` (rotation and
    camera centre of the node's similarity, see the module docstring) and ``scales`` holds
    ``σ_i``, metres per VO unit (1.0 for Pose3). Errors are GTSAM's graph error,
    ``0.5 * Σ whitened squared errors`` with the robust loss applied (for GNC, the truncated
    quadratic ``min(0.5 χ², 0.5 outlier_chi2)`` on loop and inter-session edges).
    ``outlier_edges`` and ``edge_chi2`` index the ``edges`` passed in; ``edge_chi2`` is the
    whitened squared error of each at the solution, without the robust loss.

    Shape:
        poses: node id -> (4, 4)
    """

    poses: dict[int, np.ndarray]
    scales: dict[int, float]
    initial_error: float
    final_error: float
    iterations: int
    seconds: float
    outlier_edges: list[int]
    edge_chi2: list[float]


def odometry_sigmas(
    distance_m: float,
    rotation_rad: float,
    *,
    t_frac: float = 0.02,
    r_per_m: float = 2e-4,
    floor_t_m: float = 0.02,
    floor_r_rad: float = 1e-3,
    r_frac: float = 0.01,
) -> np.ndarray:
    """Sigmas of a VO edge between two keyframes, from the motion between them.

    VO's error grows with the distance travelled, which is how KITTI scores it: the
    translation error is a few per cent of the distance (``t_frac``, 0.02 = 2 %) and the
    rotation error about 0.01 deg per metre (``r_per_m`` rad/m), plus ``r_frac`` of the turn
    itself (rotations are estimated worst while turning). The floors keep a short or static
    edge from claiming a precision that VO does not have. The same sigma goes on every axis.

    Shape:
        returns: (6,) as ``[rot_x, rot_y, rot_z (rad), t_x, t_y, t_z (m)]``
    """
    if not (math.isfinite(distance_m) and distance_m >= 0):
        raise ConfigError(f"distance_m must be finite and >= 0, got {distance_m}")
    if not math.isfinite(rotation_rad):
        raise ConfigError(f"rotation_rad must be finite, got {rotation_rad}")
    for name, value in (("t_frac", t_frac), ("r_per_m", r_per_m), ("r_frac", r_frac)):
        if not value >= 0:
            raise ConfigError(f"{name} must be >= 0, got {value}")
    if not (floor_t_m > 0 and floor_r_rad > 0):
        raise ConfigError(f"the sigma floors must be positive, got {floor_t_m} m, {floor_r_rad} rad")
    sigma_t = max(t_frac * distance_m, floor_t_m)
    sigma_r = max(r_per_m * distance_m + r_frac * abs(rotation_rad), floor_r_rad)
    return np.array([sigma_r] * 3 + [sigma_t] * 3)


# --------------------------------------------------------------------------- GTSAM conversions


def _to_pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3])


def _to_sim3(T: np.ndarray) -> gtsam.Similarity3:
    """A rigid ``[R, c]`` as a Sim(3) node of scale 1 (in general ``Similarity3(R, c / σ, σ)`` is ``[σR, c]``)."""
    return gtsam.Similarity3(gtsam.Rot3(T[:3, :3]), T[:3, 3], 1.0)


def _sim3_rigid(S: gtsam.Similarity3) -> gtsam.Pose3:
    """The metric pose ``[R, c]`` of a Sim(3) node: GTSAM stores ``c / σ`` as its translation."""
    return gtsam.Pose3(S.rotation(), S.scale() * np.asarray(S.translation()).ravel())


def _pose_matrix(pose: gtsam.Pose3) -> np.ndarray:
    return np.asarray(pose.matrix(), dtype=np.float64)


def _metric_between_sim3(measured: gtsam.Pose3) -> _ErrorFunction:
    """Error function of a CustomFactor: a rigid, metric edge between two Sim(3) nodes.

    The error is the BetweenFactorPose3 error on the nodes' metric poses. Retracting a Sim(3)
    node by ``(ω, u, λ)`` moves its metric pose by ``(ω, σ u)`` in Pose3's tangent to first
    order (the centre moves by ``σ R u``, the scale leaves it alone), so the 6x7 Jacobian of
    the metric pose is ``[[I, 0, 0], [0, σ I, 0]]``.
    """

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
        S_i = values.atSimilarity3(this.keys()[0])
        S_j = values.atSimilarity3(this.keys()[1])
        P_i, P_j = _sim3_rigid(S_i), _sim3_rigid(S_j)
        if jacobians is None:
            return np.asarray(measured.localCoordinates(P_i.between(P_j))).ravel()
        H_i = np.zeros((6, 6), order="F")
        H_j = np.zeros((6, 6), order="F")
        between = P_i.between(P_j, H_i, H_j)
        H_local = np.zeros((6, 6), order="F")
        e = measured.localCoordinates(between, None, H_local)
        for k, (S, H) in enumerate(((S_i, H_i), (S_j, H_j))):
            d_rigid = np.zeros((6, 7))
            d_rigid[:3, :3] = np.eye(3)
            d_rigid[3:, 3:6] = S.scale() * np.eye(3)
            jacobians[k] = H_local @ H @ d_rigid
        return np.asarray(e).ravel()

    return error


# --------------------------------------------------------------------------- validation


class _Components:
    """The graph's connected components (a :class:`UnionFind` of node ids) and its anchors."""

    def __init__(self, sets: UnionFind | None = None, anchors: set[int] | None = None) -> None:
        self._sets = sets or UnionFind()
        self._anchors = anchors or set()

    def add(self, key: int) -> None:
        self._sets.find(key)

    def union(self, a: int, b: int) -> None:
        self._sets.union(a, b)

    def copy(self) -> _Components:
        return _Components(self._sets.copy(), set(self._anchors))

    def anchor(self, key: int) -> None:
        self._anchors.add(key)

    def unanchored(self) -> list[int]:
        """The smallest node id (the root) of each component that has no anchor."""
        anchored = {self._sets.find(a) for a in self._anchors}
        return [group[0] for group in self._sets.groups() if group[0] not in anchored]


def _check_edges(edges: Sequence[GraphEdge], known: Mapping[int, Any] | set[int], where: str) -> None:
    for i, edge in enumerate(edges):
        if not isinstance(edge, GraphEdge):
            raise ConfigError(f"{where}: edge {i} is a {type(edge).__name__}, not a GraphEdge")
        for key in (edge.source, edge.target):
            if key not in known:
                raise ConfigError(
                    f"{where}: edge {i} ({edge.kind} {edge.source}->{edge.target}) names unknown node {key}"
                )


def _check_gauge(components: _Components, where: str) -> None:
    missing = components.unanchored()
    if missing:
        shown = ", ".join(map(str, missing[:5])) + (", ..." if len(missing) > 5 else "")
        raise ConfigError(
            f"{where}: {len(missing)} connected component(s) have no anchor (the one holding node {shown}); "
            "anchor one node in each"
        )


# --------------------------------------------------------------------------- factors


def _robust(noise: gtsam.noiseModel.Base, kernel: str, k: float) -> gtsam.noiseModel.Base:
    if kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), noise)
    if kernel == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), noise)
    # "none", and "gnc", which takes Gaussian factors and does its own reweighting
    return noise


def _edge_factor(edge: GraphEdge, config: PoseGraphConfig, kernel: str, k: float) -> gtsam.NonlinearFactor:
    """The factor of one edge; ``kernel`` of width ``k`` applies only if it is a loop/inter edge."""
    sigmas = edge.sigmas
    metric = edge.kind in _ROBUST_EDGE_KINDS
    if config.similarity and not metric:
        sigmas = np.append(sigmas, config.scale_sigma)
    noise: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    if metric:
        noise = _robust(noise, kernel, k)
    if not config.similarity:
        return gtsam.BetweenFactorPose3(edge.source, edge.target, _to_pose3(edge.T_source_target), noise)
    if metric:
        error = _metric_between_sim3(_to_pose3(edge.T_source_target))
        return gtsam.CustomFactor(noise, [edge.source, edge.target], error)
    # VO translation in the source's local units, scale ratio 1
    return gtsam.BetweenFactorSimilarity3(edge.source, edge.target, _to_sim3(edge.T_source_target), noise)


def _anchor_factor(key: int, T: np.ndarray, config: PoseGraphConfig) -> gtsam.NonlinearFactor:
    if config.similarity:
        noise = gtsam.noiseModel.Isotropic.Sigma(7, config.anchor_sigma)
        return gtsam.PriorFactorSimilarity3(key, _to_sim3(T), noise)
    noise = gtsam.noiseModel.Isotropic.Sigma(6, config.anchor_sigma)
    return gtsam.PriorFactorPose3(key, _to_pose3(T), noise)


class _Graph:
    """Builds the factor graph of one problem, with any kernel: factor k is edge k, the anchors follow."""

    def __init__(self, edges: Sequence[GraphEdge], anchors: Mapping[int, np.ndarray], config: PoseGraphConfig) -> None:
        self.edges = edges
        self.config = config
        self.anchor_factors = [_anchor_factor(key, T, config) for key, T in anchors.items()]
        # the edges without the robust loss, for the chi2 of each
        self.gaussian = [_edge_factor(edge, config, "none", 1.0) for edge in edges]
        self.robust = [edge.kind in _ROBUST_EDGE_KINDS for edge in edges] + [False] * len(anchors)

    def build(self, kernel: str, k: float) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for edge, gaussian in zip(self.edges, self.gaussian, strict=True):
            is_robust = kernel in ("cauchy", "huber") and edge.kind in _ROBUST_EDGE_KINDS
            graph.add(_edge_factor(edge, self.config, kernel, k) if is_robust else gaussian)
        for factor in self.anchor_factors:
            graph.add(factor)
        return graph

    def chi2(self, values: gtsam.Values) -> list[float]:
        return [2.0 * float(f.error(values)) for f in self.gaussian]

    def tls_error(self, values: gtsam.Values) -> float:
        """The truncated quadratic that GNC-TLS minimises, capped at 0.5 outlier_chi2 on loop/inter edges."""
        cap = 0.5 * self.config.outlier_chi2
        graph = self.build("none", 1.0)
        return float(
            sum(
                min(graph.at(i).error(values), cap) if robust else graph.at(i).error(values)
                for i, robust in enumerate(self.robust)
            )
        )


def _lm_params(config: PoseGraphConfig, on_iteration: list[int]) -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(config.relative_error_tol)
    # counts every inner LM iteration, which GncLMOptimizer does not report itself
    params.iterationHook = lambda iteration, error_before, error_after: on_iteration.append(int(iteration))
    return params


def _cauchy_widths(chi2: Sequence[float], robust: Sequence[bool], k_final: float) -> list[float]:
    """Kernel widths for graduated Cauchy, from the largest loop residual at the start down to ``k_final``.

    Far from the solution a true loop has a residual of hundreds of sigmas, where Cauchy's
    weight (1 / (1 + r²/k²)) is so small that LM stalls in a local minimum that ignores the
    loop. Starting with a width as large as the largest residual (every loop weighted by at
    least one half) and narrowing it by ``_ANNEAL_FACTOR`` per warm-started solve is the
    graduated non-convexity of Black and Rangarajan (IJCV 1996) for this kernel.
    """
    r_max = math.sqrt(max((c for c, r in zip(chi2, robust, strict=False) if r), default=0.0))
    widths = []
    k = r_max
    while k > k_final:
        widths.append(k)
        k /= _ANNEAL_FACTOR
    return [*widths, k_final]


# --------------------------------------------------------------------------- batch


def optimise_pose_graph(
    initial: Mapping[int, np.ndarray],
    edges: Sequence[GraphEdge],
    anchors: Iterable[int],
    config: PoseGraphConfig | None = None,
) -> PoseGraphResult:
    """Solve the pose graph; how depends on ``config.robust_kernel``:

    * ``"none"``, ``"huber"``: one Levenberg–Marquardt solve from ``initial``.
    * ``"cauchy"``: graduated Cauchy, a few warm-started LM solves with the kernel width
      narrowing from the largest loop residual at ``initial`` down to ``robust_k`` (see
      :func:`_cauchy_widths`: a single solve at the final width ignores a loop that the
      drift has put far away, even a true one).
    * ``"gnc"``: GTSAM's GncLMOptimizer with the truncated least-squares loss, truncated at
      ``outlier_chi2``, the super-linear schedule, and the odometry edges and anchors as
      known inliers. It starts from a Huber solve (convex in the residual, so it barely
      depends on how far ``initial`` has drifted) with the loop/inter edges over
      ``outlier_chi2`` there at weight 0: started from ``initial`` with every weight 1, its
      first, least-squares solve is wrecked by a false loop and the weights of the true
      loops then collapse with it. Pose3 nodes only.

    ``initial`` is every node's starting pose; ``anchors`` are the nodes held at their
    initial pose by a prior of ``anchor_sigma`` (at least one per connected component).
    Nodes that no edge names are allowed if anchored, and come back unchanged.
    ``max_iterations`` and ``relative_error_tol`` apply to each LM solve.

    Shape:
        initial: node id -> (4, 4) T_world_camera
        returns: PoseGraphResult.poses, node id -> (4, 4)
    """
    config = config or PoseGraphConfig()
    nodes = {}
    for key, T in initial.items():
        if isinstance(key, bool) or not isinstance(key, int | np.integer) or key < 0:
            raise ConfigError(f"node ids must be ints >= 0, got {key!r}")
        nodes[int(key)] = _check_pose(T, f"initial pose of node {key}")
    if not nodes:
        raise ConfigError("optimise_pose_graph: no nodes")
    edges = list(edges)
    _check_edges(edges, nodes, "optimise_pose_graph")
    anchor_keys = sorted({int(a) for a in anchors})
    if not anchor_keys:
        raise ConfigError("optimise_pose_graph: anchors is empty; anchor at least one node per connected component")
    unknown = [a for a in anchor_keys if a not in nodes]
    if unknown:
        raise ConfigError(f"optimise_pose_graph: anchors {unknown} are not nodes of the graph")
    if config.similarity and config.robust_kernel == "gnc":
        # GNC reweights by cloning every factor, and GTSAM cannot clone a Python CustomFactor
        raise ConfigError("robust_kernel 'gnc' needs Pose3 nodes; use 'cauchy' or 'huber' with similarity=True")
    components = _Components()
    for key in nodes:
        components.add(key)
    for edge in edges:
        components.union(edge.source, edge.target)
    for a in anchor_keys:
        components.anchor(a)
    _check_gauge(components, "optimise_pose_graph")

    problem = _Graph(edges, {a: nodes[a] for a in anchor_keys}, config)
    values = gtsam.Values()
    for key, T in nodes.items():
        values.insert(key, _to_sim3(T) if config.similarity else _to_pose3(T))
    iterations: list[int] = []
    params = _lm_params(config, iterations)

    start = time.perf_counter()
    if config.robust_kernel == "gnc":
        initial_error = problem.tls_error(values)
        seed = gtsam.LevenbergMarquardtOptimizer(problem.build("huber", config.robust_k), values, params).optimize()
        weights = np.ones(len(problem.robust))
        for i, (chi2, robust) in enumerate(zip(problem.chi2(seed), problem.robust, strict=False)):
            if robust and chi2 > config.outlier_chi2:
                weights[i] = 0.0
        gnc_params = gtsam.GncLMParams(params)
        gnc_params.setLossType(gtsam.GncLossType.TLS)
        # a gross outlier starts mu at GTSAM's floor of 1e-6; the linear schedule then raises
        # it 1.4x per round and the true loops' weights decay to 0 on the way (measured)
        gnc_params.setScheduler(gtsam.GncScheduler.SuperLinear)
        gnc_params.setKnownInliers([i for i, robust in enumerate(problem.robust) if not robust])
        gnc = gtsam.GncLMOptimizer(problem.build("none", 1.0), seed, gnc_params)
        gnc.setInlierCostThresholds(0.5 * config.outlier_chi2)
        gnc.setWeights(weights)
        solution = gnc.optimize()
        final_error = problem.tls_error(solution)
    else:
        graph = problem.build(config.robust_kernel, config.robust_k)
        initial_error = float(graph.error(values))
        widths = (
            _cauchy_widths(problem.chi2(values), problem.robust, config.robust_k)
            if config.robust_kernel == "cauchy"
            else [config.robust_k]
        )
        solution = values
        for k in widths:
            stage = problem.build(config.robust_kernel, k)
            solution = gtsam.LevenbergMarquardtOptimizer(stage, solution, params).optimize()
        final_error = float(graph.error(solution))
    seconds = time.perf_counter() - start

    edge_chi2 = problem.chi2(solution)
    outliers = [
        i
        for i, (edge, chi2) in enumerate(zip(edges, edge_chi2, strict=True))
        if edge.kind in _ROBUST_EDGE_KINDS and chi2 > config.outlier_chi2
    ]
    poses: dict[int, np.ndarray] = {}
    scales: dict[int, float] = {}
    for key in nodes:
        if config.similarity:
            S = solution.atSimilarity3(key)
            poses[key] = _pose_matrix(_sim3_rigid(S))
            scales[key] = float(S.scale())
        else:
            poses[key] = _pose_matrix(solution.atPose3(key))
            scales[key] = 1.0
    return PoseGraphResult(
        poses=poses,
        scales=scales,
        initial_error=initial_error,
        final_error=final_error,
        iterations=len(iterations),
        seconds=seconds,
        outlier_edges=outliers,
        edge_chi2=edge_chi2,
    )


# --------------------------------------------------------------------------- incremental


class IncrementalPoseGraph:
    """iSAM2 over the same edges: add nodes and edges as keyframes arrive, update, read the estimate.

    Pose3 nodes only (``similarity=True`` is refused), and Huber, Cauchy or no kernel on
    loop and inter-session edges; GNC re-solves from scratch, so it is batch-only. Without
    a config the kernel is Huber, not the batch default Cauchy: iSAM2 cannot graduate the
    kernel, and a plain Cauchy ignores a loop that arrives far from the estimate (measured
    on the synthetic drive of the tests: the loop is dropped and the map stays drifted).

    Each :meth:`add` is one ``ISAM2.update``: one Gauss–Newton step on the affected part
    of the tree, relinearising the variables whose tangent delta exceeds
    ``relinearize_threshold``. That settles ordinary keyframes, but a loop that moves the
    map by metres needs a few more steps: call :meth:`refine` after adding one (LIO-SAM
    does the same), or accept that the next :meth:`add` finishes the job.
    """

    def __init__(self, config: PoseGraphConfig | None = None, *, relinearize_threshold: float = 0.01) -> None:
        self.config = config or PoseGraphConfig(robust_kernel="huber")
        if self.config.similarity:
            raise ConfigError("IncrementalPoseGraph supports Pose3 nodes only (similarity=False)")
        if self.config.robust_kernel == "gnc":
            raise ConfigError("robust_kernel 'gnc' is batch-only; use optimise_pose_graph, or 'cauchy'/'huber' here")
        if not relinearize_threshold > 0:
            raise ConfigError(f"relinearize_threshold must be positive, got {relinearize_threshold}")
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._components = _Components()
        # every node's initial guess: an anchor added later is held there, as in the batch
        self._initial: dict[int, np.ndarray] = {}

    @property
    def nodes(self) -> frozenset[int]:
        return frozenset(self._initial)

    def add(
        self, new_nodes: Mapping[int, np.ndarray], new_edges: Sequence[GraphEdge], anchors: Iterable[int] = ()
    ) -> None:
        """One iSAM2 update with new keyframes, new edges (which may name old nodes) and new anchors.

        ``new_nodes`` are initial guesses for nodes not seen before. After the update every
        connected component must hold an anchor, and every new node must be named by a new
        edge or be a new anchor (iSAM2 has no other way to place it). Nothing is changed
        when a check fails.

        Shape:
            new_nodes: node id -> (4, 4) T_world_camera
        """
        fresh: dict[int, np.ndarray] = {}
        for key, T in new_nodes.items():
            if isinstance(key, bool) or not isinstance(key, int | np.integer) or key < 0:
                raise ConfigError(f"node ids must be ints >= 0, got {key!r}")
            if int(key) in self._initial:
                raise ConfigError(f"IncrementalPoseGraph.add: node {key} was added before")
            fresh[int(key)] = _check_pose(T, f"initial pose of node {key}")
        new_edges = list(new_edges)
        known = set(self._initial) | set(fresh)
        _check_edges(new_edges, known, "IncrementalPoseGraph.add")
        anchor_keys = sorted({int(a) for a in anchors})
        unknown = [a for a in anchor_keys if a not in known]
        if unknown:
            raise ConfigError(f"IncrementalPoseGraph.add: anchors {unknown} are not nodes of the graph")
        named = {k for e in new_edges for k in (e.source, e.target)} | set(anchor_keys)
        orphans = sorted(set(fresh) - named)
        if orphans:
            raise ConfigError(f"IncrementalPoseGraph.add: new nodes {orphans} have no edge and no anchor")
        # check the gauge on a copy, so that a refused call leaves the graph as it was
        components = self._components.copy()
        for key in fresh:
            components.add(key)
        for edge in new_edges:
            components.union(edge.source, edge.target)
        for a in anchor_keys:
            components.anchor(a)
        _check_gauge(components, "IncrementalPoseGraph.add")

        graph = gtsam.NonlinearFactorGraph()
        for edge in new_edges:
            graph.add(_edge_factor(edge, self.config, self.config.robust_kernel, self.config.robust_k))
        values = gtsam.Values()
        for key, T in fresh.items():
            values.insert(key, _to_pose3(T))
        initial = {**self._initial, **fresh}
        for a in anchor_keys:
            graph.add(_anchor_factor(a, initial[a], self.config))
        self._isam.update(graph, values)
        self._components = components
        self._initial = initial

    def refine(self, updates: int = 2) -> None:
        """Run ``updates`` more iSAM2 steps with no new factors, to settle after a loop closure."""
        if updates < 1:
            raise ConfigError(f"refine: updates must be >= 1, got {updates}")
        for _ in range(updates):
            self._isam.update()

    def estimate(self) -> dict[int, np.ndarray]:
        """The current estimate of every node.

        Shape:
            returns: node id -> (4, 4) T_world_camera
        """
        if not self._initial:
            return {}
        values = self._isam.calculateEstimate()
        return {key: _pose_matrix(values.atPose3(key)) for key in sorted(self._initial)}
