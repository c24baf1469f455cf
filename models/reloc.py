"""Relocalization against a keyframe map, both couplings of the paper's §3.1.

**Loosely coupled** (:func:`relocalize_loose`, the paper's experiments): embed the query,
find the keyframe with the smallest embedding distance, decide whether that match is real
(Fig. 6: the minimum must stand out from the distances to the rest of the map), then refine
with the geometry between the keyframe image and the query: ``T_world_query = T_world_kf ·
T_kf_query`` (see "Refinement" below).

**Tightly coupled** (:class:`RelocHead`, :func:`relocalize_tight`): "a dense neural network
that estimates position and orientation directly from mapping embeddings", trained per map
by ``models.train.reloc_head.train_reloc_head``.

The nearest-neighbour search is pluggable through :class:`EmbeddingIndex`; the default
:class:`BruteForceIndex` is exact numpy. This module never imports faiss: the service's
own index module implements the protocol.

Outliers and confidence (loose coupling)
----------------------------------------
Fig. 6 shows that for a frame that is not a keyframe, the best distance is "considerably
lower than the mean distance of all the keyframes", while several similar keyframes may
compete. Keyframes near the best match in space are part of the match, not competitors
(their distances are legitimately small, and EDL makes them so on purpose), so both tests
look only at the *far* keyframes, those more than ``far_m`` metres from the best match:

* ratio test (Lowe's, but across places): ``ratio = d_best / min(d_far)``. A query from
  somewhere the map has never seen has its best match at one place and an almost equally
  good one at another, so the ratio is near 1; a real match is much closer than anything
  elsewhere on the map.
* robust z-score: ``z = (median(d_far) - d_best) / (1.4826 · MAD(d_far))``, the number of
  robust standard deviations by which the best distance stands out from the distribution
  of distances to other places (the histogram of Fig. 5/6).

Each becomes a score in (0, 1) by a logistic around its threshold,
``s_ratio = σ((ratio_max - ratio) / ratio_temperature)`` and
``s_z = σ((z - z_min) / z_temperature)``, and ``confidence = min(s_ratio, s_z)`` (and the
optional absolute gate ``max_distance``). So ``is_outlier`` is exactly
``confidence < 0.5``: a match is accepted only when every test passes, and the confidence
says by how much the weakest one did. With fewer than ``min_far_keyframes`` far keyframes
(a map too small to have "other places") a test cannot be run and scores 0.5, undecided.

Refinement (loose coupling)
---------------------------
A ``pair_motion_fn`` (``models.loops.pair_motion``) tells what the best keyframe's image and
the query's show of their relative motion, as a :class:`PairMotion`:

* metric (``T``, the road plane under the keyframe's camera gives the scale): the pose is
  ``T_world_kf · T`` (``method="loose+vo"``);
* the rotation and the direction only (no road plane: typically a query from another lane,
  whose baseline is sideways): a second keyframe among the candidates, 1-10 m from the best,
  gives another direction, and the query's centre is where the two rays from the keyframes
  meet (:func:`intersect_rays`; ``"loose+two-view"``). Keyframes along a road and a query
  between them are collinear, so the rays must meet at ``two_view_min_angle_deg`` or more;
* else the rotation alone, the keyframe's position kept (``"loose+rotation"``).

On the held-out route's other lane, 2.6 m to the left, the keyframe alone is 2.8 m off (the
lane), and the old VO refinement, whose net and gates know only a drive's forward steps, made
its rotation worse: 4.5 degrees against the keyframe's 1.0 (BENCHMARKS §12b).

Places checked by their geometry
--------------------------------
The embedding's best match is sometimes another place, or the right place a few metres too
far along the road, where the next candidates hold the right one: under a changed world the
right place is among the first five more often than it is first (BENCHMARKS §12). A pair at
the right place finds a motion that hundreds of correspondences fit; a pair between two
places seldom closes the flow's round trip at all. So where the best match's pair tells
nothing, or it fails the outlier test and its pair is weak, the pairs of up to
``verify_places`` more places among the search's neighbours are measured too (each place the
nearest candidate more than ``far_m / 2`` from those before it), and the place whose motion
the most correspondences fit
(:attr:`PairMotion.support`) is answered, its keyframe refined as above. The confidence is
then that keyframe's own, so an answer the embedding did not rank first is still flagged as
an outlier: the geometry chose among places, it does not vouch for the answer. A match that
passes the test and whose pair finds a motion costs nothing more, and so does a flagged one
whose pair rests on ``verify_below_support`` correspondences or more: of the flagged matches
whose pair found a motion on the held-out route's changed drives, 96 % of the wrong ones rested
on fewer than 500 and 79 % of the right ones on more. A pair that found its correspondences
only on the two images equalized (:attr:`PairMotion.equalized`: the query came under other
light than the map) tells the query's later pairs to go straight to them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the universal spelling)
from torch import nn

from models.checkpoint import read_checkpoint
from models.errors import ConfigError, ShapeError, WeightsError

if TYPE_CHECKING:
    from models.mapper import MappingEncoder


@dataclass(frozen=True)
class PairMotion:
    """What one keyframe image and the query image show of T_kf_query.

    ``T`` (4, 4) when the motion is metric; else ``R`` (3, 3) and ``t_unit`` (3,), the
    rotation and the direction of the query's centre from the keyframe, when only those are
    known; all None when the pair told nothing (``reason`` says why).
    """

    T: np.ndarray | None = None
    R: np.ndarray | None = None
    t_unit: np.ndarray | None = None
    reason: str = ""
    # the correspondences the motion rests on (those that fit it); 0 where there is no motion
    support: int = 0
    # its correspondences came from the two images equalized (models.loops.equalized_grey):
    # the query's light differs from the map's, and its next pairs go straight to them
    equalized: bool = False

    @property
    def found(self) -> bool:
        """Whether the pair told a motion, metric or up to scale."""
        return self.T is not None or self.R is not None


class PairMotionFn(Protocol):
    """(keyframe id, keyframe image, query image) -> what the pair shows; the id names the
    keyframe's camera, which may be another vehicle's than the query's. ``equalized``: an
    earlier pair of this query needed its images equalized (``PairMotion.equalized``), so this
    one may go straight to them."""

    def __call__(
        self, keyframe_id: int, kf_image: np.ndarray, query_image: np.ndarray, *, equalized: bool = False
    ) -> PairMotion: ...


def intersect_rays(
    c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray, min_angle_deg: float
) -> tuple[np.ndarray, float] | None:
    """Where two rays ``c + s d`` (s > 0, d unit) come closest: the midpoint and the gap (m).

    None when they are within ``min_angle_deg`` of parallel or antiparallel (then the point
    along them is ill-conditioned) or when the closest approach lies behind either origin.
    """
    cos = float(np.clip(d1 @ d2, -1.0, 1.0))
    if np.degrees(np.arccos(abs(cos))) < min_angle_deg:
        return None
    A = np.stack([d1, -d2], axis=1)
    s = np.linalg.lstsq(A, c2 - c1, rcond=None)[0]
    if s[0] <= 0 or s[1] <= 0:
        return None
    p1, p2 = c1 + s[0] * d1, c2 + s[1] * d2
    return 0.5 * (p1 + p2), float(np.linalg.norm(p1 - p2))


def two_view_pose(
    motion_1: tuple[np.ndarray, np.ndarray],
    direction_2: np.ndarray,
    T_1_2: np.ndarray,
    min_angle_deg: float = 10.0,
    max_gap_m: float = 0.5,
    max_gap_frac: float = 0.1,
) -> np.ndarray | None:
    """T_1_q of a camera q seen from two posed cameras 1 and 2, from the directions alone.

    ``motion_1`` is (R_1_q, t_unit): q's rotation and the direction of its centre in camera
    1's frame; ``direction_2`` the direction of q's centre in camera 2's frame; ``T_1_2`` camera
    2's pose in camera 1's frame (metric: it gives the scale). q's centre is where the two rays
    meet (:func:`intersect_rays`); None when they meet at under ``min_angle_deg``, behind
    either camera, or pass farther than ``max_gap_m`` plus ``max_gap_frac`` of the distance
    apart.
    """
    R_1q, d1 = motion_1
    met = intersect_rays(np.zeros(3), d1, T_1_2[:3, 3], T_1_2[:3, :3] @ direction_2, min_angle_deg)
    if met is None:
        return None
    centre, gap = met
    if gap > max_gap_m + max_gap_frac * float(np.linalg.norm(centre)):
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_1q, centre
    return T


# --------------------------------------------------------------------------- search


@runtime_checkable
class EmbeddingIndex(Protocol):
    """Nearest-neighbour search over keyframe embeddings.

    Distances are plain Euclidean (L2) distances, not squared: an adapter over a FAISS
    ``IndexFlatL2``/HNSW, which return squared distances, takes the square root. Ids are the
    keyframe ids the caller registered (int64), not row numbers.
    """

    def __len__(self) -> int: ...

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, D) float32 -> (distances (Q, k) float32 ascending, ids (Q, k) int64).

        When the index holds fewer than k vectors, the tail is padded with distance inf and id -1.
        """
        ...

    def distances_to_all(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(D,) float32 -> (distances (M,) float32, ids (M,) int64) to every keyframe, or to a
        large uniform sample of them (M <= N) for indexes too big to scan per query (the
        nearest other place then comes from the search, see :func:`relocalize_loose`)."""
        ...


def squared_norms(embeddings: np.ndarray) -> np.ndarray:
    """(N,) float64 squared norms of (N, D) rows, summed in float64 without a float64 copy of them."""
    return np.einsum("nd,nd->n", embeddings, embeddings, dtype=np.float64)


class BruteForceIndex:
    """Exact search over an (N, D) array, in numpy; the default :class:`EmbeddingIndex`."""

    def __init__(
        self, embeddings: np.ndarray, ids: np.ndarray | None = None, sq_norms: np.ndarray | None = None
    ) -> None:
        """``sq_norms`` (N,) float64 are the rows' squared norms where the caller keeps them
        (:func:`squared_norms`): at 100k rows they are half of building the index."""
        emb = np.ascontiguousarray(embeddings, dtype=np.float32)
        if emb.ndim != 2:
            raise ShapeError(f"BruteForceIndex: expected embeddings (N, D), got {emb.shape}")
        self.embeddings = emb
        self.ids = np.arange(len(emb), dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64)
        if self.ids.shape != (len(emb),):
            raise ShapeError(f"BruteForceIndex: expected ids ({len(emb)},), got {self.ids.shape}")
        if sq_norms is None:
            sq_norms = squared_norms(emb)
        elif np.shape(sq_norms) != (len(emb),):
            raise ShapeError(f"BruteForceIndex: expected sq_norms ({len(emb)},), got {np.shape(sq_norms)}")
        self._sq_norms = np.asarray(sq_norms, dtype=np.float64)

    def __len__(self) -> int:
        return len(self.embeddings)

    def _check(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != self.embeddings.shape[1]:
            raise ShapeError(f"BruteForceIndex: expected queries (Q, {self.embeddings.shape[1]}), got {q.shape}")
        return q

    def _all(self, q: np.ndarray) -> np.ndarray:
        q_sq = (q.astype(np.float64) ** 2).sum(1)[:, None]
        sq = q_sq + self._sq_norms[None] - 2.0 * (q @ self.embeddings.T)
        # the expanded form cancels catastrophically for near-duplicates (float32 dot
        # products); recompute those few pairs directly
        close = np.argwhere(sq < 1e-3 * (q_sq + self._sq_norms[None]))
        if len(close):
            diff = q[close[:, 0]].astype(np.float64) - self.embeddings[close[:, 1]].astype(np.float64)
            sq[close[:, 0], close[:, 1]] = (diff**2).sum(1)
        return np.sqrt(np.maximum(sq, 0.0))

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = self._check(queries)
        if k < 1:
            raise ConfigError(f"search: k must be >= 1, got {k}")
        n = len(self)
        dist = np.full((len(q), k), np.inf, np.float32)
        ids = np.full((len(q), k), -1, np.int64)
        if n == 0:
            return dist, ids
        kk = min(k, n)
        d = self._all(q)
        top = np.argpartition(d, kk - 1, axis=1)[:, :kk] if kk < n else np.tile(np.arange(n), (len(q), 1))
        # exact distances for the few winners: the expanded form above loses ~1e-4 near zero
        exact = np.linalg.norm(q[:, None, :].astype(np.float64) - self.embeddings[top].astype(np.float64), axis=-1)
        order = np.argsort(exact, axis=1, kind="stable")
        dist[:, :kk] = np.take_along_axis(exact, order, 1)
        ids[:, :kk] = self.ids[np.take_along_axis(top, order, 1)]
        return dist, ids

    def distances_to_all(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = self._check(np.asarray(query)[None] if np.ndim(query) == 1 else query)
        if len(q) != 1:
            raise ShapeError(f"distances_to_all: expected one query (D,), got {q.shape}")
        return self._all(q)[0].astype(np.float32), self.ids.copy()


# --------------------------------------------------------------------------- keyframes


@dataclass(frozen=True)
class KeyframeSet:
    """A map's keyframes as plain arrays (what a map bundle or the keyframes table holds).

    ``images`` is either indexable by row (a list or an (N, H, W, 3) array) or a function
    from keyframe id to image, so that a large map need not hold every image in memory.

    Shape:
        - poses: (N, 4, 4) T_world_keyframe
        - ids: (N,) int64, unique (default 0..N-1)
        - embeddings: (N, D) float32, or None when the caller brings its own index
    """

    poses: np.ndarray
    ids: np.ndarray | None = None
    embeddings: np.ndarray | None = None
    images: Sequence[np.ndarray] | np.ndarray | Callable[[int], np.ndarray] | None = None
    _order: np.ndarray = field(init=False, repr=False, compare=False)
    _sorted_ids: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ShapeError(f"KeyframeSet: expected poses (N, 4, 4), got {poses.shape}")
        ids = np.arange(len(poses), dtype=np.int64) if self.ids is None else np.asarray(self.ids, dtype=np.int64)
        if ids.shape != (len(poses),):
            raise ShapeError(f"KeyframeSet: expected ids ({len(poses)},), got {ids.shape}")
        if self.embeddings is not None:
            emb = np.asarray(self.embeddings, dtype=np.float32)
            if emb.ndim != 2 or len(emb) != len(poses):
                raise ShapeError(f"KeyframeSet: expected embeddings ({len(poses)}, D), got {emb.shape}")
            object.__setattr__(self, "embeddings", emb)
        order = np.argsort(ids, kind="stable")
        if len(ids) and np.any(np.diff(ids[order]) == 0):
            raise ConfigError("KeyframeSet: keyframe ids must be unique")
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "_order", order)
        object.__setattr__(self, "_sorted_ids", ids[order])

    def __len__(self) -> int:
        return len(self.poses)

    def _find(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions in the sorted ids, whether each id is there), by binary search."""
        ids = np.asarray(ids, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self._sorted_ids, ids), max(len(self._sorted_ids) - 1, 0))
        if len(self._sorted_ids) == 0:
            return pos, np.zeros(ids.shape, dtype=bool)
        return pos, self._sorted_ids[pos] == ids

    def has(self, ids: np.ndarray) -> np.ndarray:
        """Whether each keyframe id is in the set: a boolean array of the shape of ``ids``."""
        return self._find(ids)[1]

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """Row numbers of keyframe ids; raises ConfigError for an id that is not in the set."""
        pos, found = self._find(ids)
        if not found.all():
            missing = np.asarray(ids, dtype=np.int64)[~found]
            raise ConfigError(f"keyframe ids {missing[:5].tolist()} are not in the keyframe set")
        return self._order[pos]

    def pose(self, keyframe_id: int) -> np.ndarray:
        return self.poses[int(self.rows(np.array([keyframe_id]))[0])].copy()

    def image(self, keyframe_id: int) -> np.ndarray | None:
        if self.images is None:
            return None
        if callable(self.images):
            return self.images(int(keyframe_id))
        return np.asarray(self.images[int(self.rows(np.array([keyframe_id]))[0])])

    def index(self) -> BruteForceIndex:
        if self.embeddings is None:
            raise ConfigError("KeyframeSet has no embeddings: pass an EmbeddingIndex or the embeddings")
        return BruteForceIndex(self.embeddings, self.ids)


# --------------------------------------------------------------------------- loose coupling


@dataclass(frozen=True)
class LooseRelocConfig:
    """Options of :func:`relocalize_loose`; see the module docstring for the tests."""

    k: int = 10  # candidates returned (and searched first)
    # the search asks for at least this many neighbours: where the index answers the
    # distance distribution from a sample, the nearest "other place" of the ratio test is
    # the first far one among them (the sample would miss it)
    search_k: int = 64
    far_m: float = 10.0  # keyframes farther than this from the best match are "other places"
    # provisional, from a mapper trained on a synthetic drive: true matches (non-keyframes,
    # photometrically perturbed) had ratio median 0.54-0.59 (p90 0.7-0.82) and z median 3.3
    # (p10 2.6-2.8); queries from an unseen world had ratio p10 0.85 and z p90 2.7. The
    # ratio test is the discriminating one, z the sanity check. Re-calibrate per encoder
    # with the true_match_* figures the mapper trainer logs.
    ratio_max: float = 0.8
    ratio_temperature: float = 0.05
    z_min: float = 2.5
    z_temperature: float = 0.5
    min_far_keyframes: int = 5
    # an absolute ceiling on the best distance, per encoder; None = off
    max_distance: float | None = None
    distance_temperature: float = 0.02
    # VO estimates that put the query farther than this from the keyframe are not trusted:
    # a matched keyframe is by construction near the query, so such a T_rel is a VO failure
    max_refine_translation_m: float = 20.0
    # the query's centre from two keyframes' directions (see "Refinement"): the second keyframe
    # is 1-10 m from the best and looks the same way within 30 degrees; the rays must meet at
    # 10 degrees or more and pass within 0.5 m (plus 10 % of the distance) of each other
    two_view_min_separation_m: float = 1.0
    two_view_max_separation_m: float = 10.0
    two_view_max_axis_deg: float = 30.0
    two_view_min_angle_deg: float = 10.0
    two_view_max_gap_m: float = 0.5
    two_view_max_gap_frac: float = 0.1
    # where the best match is flagged, or its pair tells nothing, the pairs of up to this many
    # more places among the search's neighbours are measured too, and the place whose motion the most
    # correspondences fit is answered (see "Places checked by their geometry"); 0 = off
    verify_places: int = 2
    # ... but a flagged match whose pair holds only where it rests on fewer correspondences than
    # this, twice the pair's minimum (models.loops.LoopConfig.min_points): a pair at the right
    # place mostly has more, one at another place fewer (BENCHMARKS §12i)
    verify_below_support: int = 500

    def __post_init__(self) -> None:
        if self.k < 1 or self.far_m <= 0 or self.min_far_keyframes < 1 or self.verify_places < 0:
            raise ConfigError(f"invalid LooseRelocConfig {self}")
        if min(self.ratio_temperature, self.z_temperature, self.distance_temperature) <= 0:
            raise ConfigError("LooseRelocConfig temperatures must be positive")


@dataclass(frozen=True)
class RelocResult:
    """The answer of a relocalization.

    ``pose`` is T_world_query. ``candidates`` are the k best keyframes as
    (keyframe id, embedding distance, T_world_keyframe), best first. ``method`` is
    ``"loose+vo"`` (keyframe pose refined by the pair's metric motion), ``"loose+two-view"``
    (the query's centre where two keyframes' directions meet, the rotation from the best),
    ``"loose+rotation"`` (the rotation refined, the keyframe's position kept), ``"loose"``
    (keyframe pose as is: no refinement given, no images, or the pair told nothing) or
    ``"tight"``.
    """

    pose: np.ndarray
    keyframe_id: int | None
    distance: float
    confidence: float
    is_outlier: bool
    method: str
    candidates: list[tuple[int, float, np.ndarray]] = field(default_factory=list)
    ratio: float | None = None
    z_score: float | None = None
    # how many candidate places had their pair measured: 0 without a refinement, 1 the best alone
    places_verified: int = 0


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(min(x, 60.0), -60.0)))


def match_statistics(
    best_distance: float,
    best_position: np.ndarray,
    distances: np.ndarray,
    positions: np.ndarray,
    conf: LooseRelocConfig,
    neighbours: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, float | None, float | None]:
    """(confidence, ratio, z) of a best match against the distances to the rest of the map.

    ``distances`` may be to a uniform sample of the map: the median and spread of z need no
    more. The ratio needs the nearest other place itself, which ``neighbours`` (the search's
    nearest keyframes, as distances and positions) supply where the sample misses it.

    Shape: best_position (3,); distances (M,); positions (M, 3) of the same keyframes;
    neighbours ((K,), (K, 3)).
    """
    far = np.linalg.norm(positions - best_position[None], axis=1) > conf.far_m
    d_far = np.asarray(distances, dtype=np.float64)[far]
    scores: list[float] = []
    ratio: float | None = None
    z: float | None = None
    if len(d_far) >= conf.min_far_keyframes:
        nearest_far = float(d_far.min())
        if neighbours is not None:
            nd, npos = neighbours
            n_far = np.linalg.norm(np.asarray(npos) - best_position[None], axis=1) > conf.far_m
            if n_far.any():
                nearest_far = min(nearest_far, float(np.asarray(nd, dtype=np.float64)[n_far].min()))
        ratio = float(best_distance / max(nearest_far, 1e-12))
        med = float(np.median(d_far))
        mad = float(np.median(np.abs(d_far - med)))
        # a floor on the spread: a map whose other places are all equidistant is not evidence
        sigma = max(1.4826 * mad, 1e-3 * med, 1e-9)
        z = (med - best_distance) / sigma
        scores.append(_sigmoid((conf.ratio_max - ratio) / conf.ratio_temperature))
        scores.append(_sigmoid((z - conf.z_min) / conf.z_temperature))
    else:
        scores.append(0.5)
    if conf.max_distance is not None:
        scores.append(_sigmoid((conf.max_distance - best_distance) / conf.distance_temperature))
    return min(scores), ratio, z


def _service_size(img: np.ndarray) -> np.ndarray:
    from models.mapper import SERVICE_IMAGE_SIZE

    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ShapeError(f"relocalization images must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    w, h = SERVICE_IMAGE_SIZE
    if img.shape[:2] != (h, w):
        import cv2

        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return img


def relocalize_loose(
    keyframes: KeyframeSet,
    *,
    query_embedding: np.ndarray | None = None,
    query_image: np.ndarray | None = None,
    encoder: MappingEncoder | None = None,
    index: EmbeddingIndex | None = None,
    pair_motion_fn: PairMotionFn | None = None,
    conf: LooseRelocConfig | None = None,
    device: str | torch.device = "cpu",
) -> RelocResult:
    """Loosely coupled relocalization (§3.1): nearest keyframe embedding, outlier test, VO refinement.

    The query is given as an embedding, or as an image plus the ``encoder`` that embedded the
    keyframes. With ``pair_motion_fn`` and both images (the query's and, through
    ``keyframes.images``, the best keyframe's) the keyframe pose is refined as the module's
    "Refinement" says: by the best keyframe's pair, ``pose = T_world_kf @ T_kf_query``, and by
    a second keyframe's where the first gives no scale. The other candidates are returned for a
    caller that wants to verify more (loop closure does, ROADMAP).

    Shape:
        - query_embedding: (D,) float32; query_image: (H, W, 3) uint8 RGB (resized to
          416x128 for VO, and by the encoder to its own size)
        - result.pose: (4, 4) T_world_query
    """
    conf = conf or LooseRelocConfig()
    if query_embedding is None:
        if query_image is None or encoder is None:
            raise ConfigError("relocalize_loose needs query_embedding, or query_image and the encoder")
        from models.mapper import embed_images

        query_embedding = embed_images(encoder, np.asarray(query_image)[None], device)[0]
    q = np.asarray(query_embedding, dtype=np.float32)
    if q.ndim != 1:
        raise ShapeError(f"relocalize_loose: expected one query embedding (D,), got {q.shape}")
    index = index if index is not None else keyframes.index()
    if len(index) == 0 or len(keyframes) == 0:
        raise ConfigError("relocalize_loose: the map has no keyframes")

    wide_d, wide_ids = index.search(q[None], max(conf.k, conf.search_k))
    keep = wide_ids[0] >= 0
    wide_d, wide_ids = wide_d[0][keep].astype(np.float64), wide_ids[0][keep]
    wide_poses = keyframes.poses[keyframes.rows(wide_ids)]
    top_d, top_ids, top_poses = wide_d[: conf.k], wide_ids[: conf.k], wide_poses[: conf.k]
    best_id, best_d, T_world_kf = int(top_ids[0]), float(top_d[0]), top_poses[0]

    all_d, all_ids = index.distances_to_all(q)
    all_pos = keyframes.poses[keyframes.rows(all_ids), :3, 3]
    confidence, ratio, z = match_statistics(
        best_d, T_world_kf[:3, 3], all_d, all_pos, conf, neighbours=(wide_d, wide_poses[:, :3, 3])
    )

    pose, method, places = T_world_kf.copy(), "loose", 0
    kf_image = keyframes.image(best_id) if pair_motion_fn is not None and query_image is not None else None
    if pair_motion_fn is not None and query_image is not None and kf_image is not None:
        q_image = _service_size(query_image)
        m1 = pair_motion_fn(best_id, _service_size(kf_image), q_image)
        row, motion, places, equalized = 0, m1, 1, m1.equalized
        doubtful = not m1.found or (confidence < 0.5 and m1.support < conf.verify_below_support)
        if conf.verify_places > 0 and doubtful:
            row, motion, places, equalized = _check_places(
                keyframes, pair_motion_fn, q_image, wide_ids, wide_poses, m1, conf
            )
        if row:
            best_id, best_d, T_world_kf = int(wide_ids[row]), float(wide_d[row]), wide_poses[row]
            confidence, ratio, z = match_statistics(
                best_d, T_world_kf[:3, 3], all_d, all_pos, conf, neighbours=(wide_d, wide_poses[:, :3, 3])
            )
        others = np.arange(len(wide_ids)) != row
        pose, method = _refine_by_pairs(
            keyframes,
            pair_motion_fn,
            T_world_kf,
            motion,
            q_image,
            wide_ids[others],
            wide_poses[others],
            conf,
            equalized=equalized,
        )
    candidates = [(int(i), float(d), p.copy()) for i, d, p in zip(top_ids, top_d, top_poses, strict=True)]
    return RelocResult(
        pose=pose,
        keyframe_id=best_id,
        distance=best_d,
        confidence=float(confidence),
        is_outlier=bool(confidence < 0.5),
        method=method,
        candidates=candidates,
        ratio=ratio,
        z_score=z,
        places_verified=places,
    )


def _check_places(
    keyframes: KeyframeSet,
    pair_motion_fn: PairMotionFn,
    query_image: np.ndarray,
    wide_ids: np.ndarray,
    wide_poses: np.ndarray,
    m1: PairMotion,
    conf: LooseRelocConfig,
) -> tuple[int, PairMotion, int, bool]:
    """The place whose pair the most correspondences fit, of the best and up to
    ``conf.verify_places`` more among the search's neighbours (best first): (its row among
    them, its pair, the places measured, whether a pair needed the images equalized). Each
    further place is the nearest candidate in embedding distance that lies more than
    ``far_m / 2`` from every place before it. The best keeps its place on a tie, and where no
    place's pair finds a motion. Once a pair needed its images equalized, the later ones go
    straight to them."""
    rows = [0]
    best_row, best_motion, equalized = 0, m1, m1.equalized
    best_support = m1.support if m1.found else -1
    for r in range(1, len(wide_ids)):
        if len(rows) > conf.verify_places:
            break
        if any(np.linalg.norm(wide_poses[r, :3, 3] - wide_poses[p, :3, 3]) <= conf.far_m / 2 for p in rows):
            continue
        image = keyframes.image(int(wide_ids[r]))
        if image is None:
            continue
        rows.append(r)
        m = pair_motion_fn(int(wide_ids[r]), _service_size(image), query_image, equalized=equalized)
        equalized = equalized or m.equalized
        if m.found and m.support > best_support:
            best_row, best_motion, best_support = r, m, m.support
    return best_row, best_motion, len(rows), equalized


def _plausible(T: np.ndarray | None, conf: LooseRelocConfig) -> bool:
    return (
        T is not None
        and T.shape == (4, 4)
        and bool(np.all(np.isfinite(T)))
        and float(np.linalg.norm(T[:3, 3])) <= conf.max_refine_translation_m
    )


def _second_keyframe(
    best: np.ndarray, wide_ids: np.ndarray, wide_poses: np.ndarray, conf: LooseRelocConfig
) -> int | None:
    """The first of the other candidates (``wide_ids``, best first, without the answered one)
    that sees the same place from elsewhere: 1-10 m from it, its optical axis within
    ``two_view_max_axis_deg`` of the best's."""
    for i, T in zip(wide_ids, wide_poses, strict=True):
        gap = float(np.linalg.norm(T[:3, 3] - best[:3, 3]))
        cos_axis = float(np.clip(T[:3, 2] @ best[:3, 2], -1.0, 1.0))
        if (
            conf.two_view_min_separation_m <= gap <= conf.two_view_max_separation_m
            and np.degrees(np.arccos(cos_axis)) <= conf.two_view_max_axis_deg
        ):
            return int(i)
    return None


def _refine_by_pairs(
    keyframes: KeyframeSet,
    pair_motion_fn: PairMotionFn,
    T_w1: np.ndarray,
    m1: PairMotion,
    query_image: np.ndarray,
    other_ids: np.ndarray,
    other_poses: np.ndarray,
    conf: LooseRelocConfig,
    equalized: bool = False,
) -> tuple[np.ndarray, str]:
    """The answered keyframe's pose (``T_w1``, whose pair is ``m1``) refined as the module's
    "Refinement" says, a second keyframe taken from the other candidates (``other_ids``, best
    first) where it needs one: (T_world_query, method). ``equalized``: an earlier pair of the
    query needed its images equalized, so the second keyframe's goes straight to them."""
    if _plausible(m1.T, conf):
        assert m1.T is not None
        return T_w1 @ m1.T, "loose+vo"
    if m1.R is None:
        return T_w1.copy(), "loose"
    pose = T_w1.copy()
    pose[:3, :3] = T_w1[:3, :3] @ m1.R
    second = _second_keyframe(T_w1, other_ids, other_poses, conf) if m1.t_unit is not None else None
    image2 = keyframes.image(second) if second is not None else None
    if second is None or image2 is None or m1.t_unit is None:
        return pose, "loose+rotation"
    m2 = pair_motion_fn(second, _service_size(image2), query_image, equalized=equalized)
    if m2.t_unit is None or m2.R is None:
        return pose, "loose+rotation"
    T_w2 = other_poses[int(np.flatnonzero(other_ids == second)[0])]
    T_1q = two_view_pose(
        (m1.R, m1.t_unit),
        m2.t_unit,
        np.linalg.inv(T_w1) @ T_w2,
        conf.two_view_min_angle_deg,
        conf.two_view_max_gap_m,
        conf.two_view_max_gap_frac,
    )
    if T_1q is None or float(np.linalg.norm(T_1q[:3, 3])) > conf.max_refine_translation_m:
        return pose, "loose+rotation"
    return T_w1 @ T_1q, "loose+two-view"


# --------------------------------------------------------------------------- tight coupling

RELOC_HEAD_KIND = "atdn.reloc_head"
RELOC_HEAD_FORMAT = 2  # 1 was a plain pose regressor (27.6 m median on the held-out route)


@dataclass(frozen=True)
class RelocHeadConfig:
    """Build arguments of :class:`RelocHead`; stored in its checkpoint. ``anchors`` is how
    many anchor poses the head classifies among (chosen by :func:`select_anchors` at training)."""

    embedding_dim: int = 128
    hidden: tuple[int, ...] = (256, 256)
    anchors: int = 1

    def __post_init__(self) -> None:
        if self.embedding_dim < 1 or any(h < 1 for h in self.hidden) or self.anchors < 1:
            raise ConfigError(f"invalid RelocHeadConfig {self}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RelocHeadConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ConfigError(f"unknown RelocHeadConfig fields {sorted(unknown)}")
        kw: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


# two poses at one place whose viewing directions differ by 45 degrees are one anchor spacing
# apart: |f1 - f2| = 2 sin(22.5 deg) for unit forward axes f
_HEADING_CHORD_45 = 2.0 * math.sin(math.radians(22.5))


def pose_features(poses: np.ndarray, spacing_m: float) -> np.ndarray:
    """(N, 6) points whose Euclidean distance is the anchors' pose distance: the camera position
    and its forward axis scaled so that 45 degrees of heading weigh ``spacing_m`` metres.

    Shape: poses (N, 4, 4) T_world_camera.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ShapeError(f"pose_features: expected (N, 4, 4) poses, got {poses.shape}")
    return np.concatenate([poses[:, :3, 3], poses[:, :3, 2] * (spacing_m / _HEADING_CHORD_45)], axis=1)


def select_anchors(poses: np.ndarray, spacing_m: float, max_anchors: int) -> tuple[np.ndarray, float]:
    """Anchor keyframes for the tight head: (indices (K,), covering distance in metres).

    Farthest-point sampling in :func:`pose_features` space, from the first keyframe, until every
    keyframe is within ``spacing_m`` of an anchor or ``max_anchors`` are chosen; on a map too
    large for that many, the covering distance is what the cap allows (larger than asked).
    Deterministic, and O(N K) in time.
    """
    if spacing_m <= 0 or max_anchors < 1:
        raise ConfigError(f"anchor spacing must be positive and max_anchors >= 1, got {spacing_m}, {max_anchors}")
    X = pose_features(poses, spacing_m)
    if not len(X):
        raise ConfigError("select_anchors: no keyframes")
    chosen = [0]
    d = np.linalg.norm(X - X[0], axis=1)
    while len(chosen) < max_anchors and float(d.max()) > spacing_m:
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(X - X[i], axis=1))
    return np.asarray(chosen, dtype=np.int64), max(float(d.max()), spacing_m)


def rotation_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """Zhou et al. (CVPR 2019) continuous 6D rotation: Gram-Schmidt on two 3-vectors.

    The two vectors are the first two *columns* of R. Unlike quaternions (double cover, a
    sign to handle) or Euler/axis-angle (discontinuous somewhere), every 6D output maps
    smoothly to a rotation, which is what a regressor needs.
    Shape: (..., 6) -> (..., 3, 3).
    """
    if x.shape[-1] != 6:
        raise ShapeError(f"rotation_6d_to_matrix: expected (..., 6), got {tuple(x.shape)}")
    a, b = x[..., :3], x[..., 3:]
    c1 = F.normalize(a, dim=-1, eps=1e-8)
    c2 = F.normalize(b - (c1 * b).sum(-1, keepdim=True) * c1, dim=-1, eps=1e-8)
    c3 = torch.cross(c1, c2, dim=-1)
    return torch.stack([c1, c2, c3], dim=-1)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns."""
    if tuple(R.shape[-2:]) != (3, 3):
        raise ShapeError(f"matrix_to_rotation_6d: expected (..., 3, 3), got {tuple(R.shape)}")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


class RelocHead(nn.Module):
    """The tightly coupled head: a dense network from a mapping embedding to the global pose.

    A plain regressor from embedding to pose fits a 3.7 km map to only about 26 m (BENCHMARKS
    §4): the pose is far from a smooth function of the embedding over a whole map. So the head
    regresses the way anchor-point PoseNets do (Saha et al., BMVC 2018): it classifies which of
    the map's anchor poses (:func:`select_anchors`, about every 10 m and 45 degrees of heading)
    the query is at, and regresses, per anchor, the offset from it (in units of the anchor
    spacing) and the rotation (6D, :func:`rotation_6d_to_matrix`). The answer is the most
    probable anchor's. Embeddings are standardised with the map's statistics; the anchors and
    statistics are buffers, so they travel in the state dict and the checkpoint.
    """

    embedding_mean: torch.Tensor
    embedding_std: torch.Tensor
    anchor_positions: torch.Tensor
    anchor_scale: torch.Tensor

    def __init__(self, config: RelocHeadConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or RelocHeadConfig()
        self.metadata: dict[str, Any] = {}
        layers: list[nn.Module] = []
        width = config.embedding_dim
        for h in config.hidden:
            layers += [nn.Linear(width, h), nn.SiLU()]
            width = h
        self.trunk = nn.Sequential(*layers)
        # per anchor: a logit, a 3-vector offset and a 6D rotation
        self.out = nn.Linear(width, config.anchors * 10)
        self.register_buffer("embedding_mean", torch.zeros(config.embedding_dim))
        self.register_buffer("embedding_std", torch.ones(config.embedding_dim))
        self.register_buffer("anchor_positions", torch.zeros(config.anchors, 3))
        self.register_buffer("anchor_scale", torch.ones(()))

    def set_map(self, embeddings: torch.Tensor, anchor_positions: torch.Tensor, anchor_scale: float) -> None:
        """Standardise inputs with the map's statistics; set the anchors (K, 3) and their spacing."""
        if tuple(anchor_positions.shape) != (self.config.anchors, 3):
            raise ShapeError(
                f"RelocHead: expected ({self.config.anchors}, 3) anchors, got {tuple(anchor_positions.shape)}"
            )
        self.embedding_mean.copy_(embeddings.mean(0))
        self.embedding_std.copy_(embeddings.std(0, unbiased=False).clamp_min(1e-6))
        self.anchor_positions.copy_(anchor_positions)
        self.anchor_scale.fill_(float(anchor_scale))

    def forward(self, embeddings: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Embeddings -> (anchor logits (B, K), offsets (B, K, 3) in anchor spacings,
        rotation matrices (B, K, 3, 3)).

        Shape: embeddings (B, embedding_dim).
        """
        if embeddings.dim() != 2 or embeddings.shape[1] != self.config.embedding_dim:
            raise ShapeError(
                f"RelocHead: expected (B, {self.config.embedding_dim}) embeddings, got {tuple(embeddings.shape)}"
            )
        B, K = len(embeddings), self.config.anchors
        out = self.out(self.trunk((embeddings - self.embedding_mean) / self.embedding_std))
        logits, offsets, r6 = out[:, :K], out[:, K : 4 * K].view(B, K, 3), out[:, 4 * K :].view(B, K, 6)
        # start the 6D part near the identity, so early rotations are sane
        r6 = r6 + torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=out.dtype, device=out.device)
        return logits, offsets, rotation_6d_to_matrix(r6)

    def predict_poses(self, embeddings: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Embeddings (B, D) -> (T_world_camera (B, 4, 4) in metres, the chosen anchor's probability (B,))."""
        logits, offsets, R = self(embeddings)
        prob, a = F.softmax(logits, dim=1).max(dim=1)
        rows = torch.arange(len(a), device=a.device)
        T = torch.zeros((len(a), 4, 4), dtype=R.dtype, device=R.device)
        T[:, :3, :3] = R[rows, a]
        T[:, :3, 3] = self.anchor_positions[a] + offsets[rows, a] * self.anchor_scale
        T[:, 3, 3] = 1.0
        return T, prob


@torch.inference_mode()
def relocalize_tight(head: RelocHead, embedding: np.ndarray, encoder_version: str | None = None) -> np.ndarray:
    """Tightly coupled relocalization: the head's pose for one or more embeddings.

    ``encoder_version``, when given, must be the mapper version the head was trained on
    (its ``metadata["mapper_version"]``): a head reads one encoder's embedding space only.

    Shape: embedding (D,) -> (4, 4), or (B, D) -> (B, 4, 4), float64 T_world_camera.
    """
    trained_on = head.metadata.get("mapper_version")
    if encoder_version is not None and trained_on is not None and encoder_version != trained_on:
        raise WeightsError(f"reloc head was trained on mapper {trained_on}, not {encoder_version}")
    e = np.asarray(embedding, dtype=np.float32)
    single = e.ndim == 1
    if single:
        e = e[None]
    device = head.anchor_positions.device
    was_training = head.training
    head.eval()
    try:
        T = head.predict_poses(torch.from_numpy(np.ascontiguousarray(e)).to(device))[0].double().cpu().numpy()
    finally:
        head.train(was_training)
    return T[0] if single else T


def save_reloc_head(head: RelocHead, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write the head with its config, normalisation and metadata (plain values), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "kind": RELOC_HEAD_KIND,
        "format": RELOC_HEAD_FORMAT,
        "config": head.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in head.state_dict().items()},
        "metadata": {**head.metadata, **dict(metadata or {})},
    }
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_reloc_head(path: str | Path, device: str | torch.device = "cpu") -> RelocHead:
    """Rebuild a :class:`RelocHead` from its checkpoint alone, in eval mode."""
    payload = read_checkpoint(path, RELOC_HEAD_KIND, "reloc head")
    if payload.get("format") != RELOC_HEAD_FORMAT:
        raise WeightsError(
            f"{path}: reloc head format {payload.get('format')!r}, this version reads {RELOC_HEAD_FORMAT}; retrain it "
            "(the map-building worker does so for the service's maps)"
        )
    try:
        head = RelocHead(RelocHeadConfig.from_dict(payload["config"]))
        head.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, RuntimeError, ConfigError) as exc:
        raise WeightsError(f"{path}: malformed reloc head checkpoint ({exc})") from None
    head.metadata = dict(payload.get("metadata", {}))
    return head.to(device).eval()
