import dataclasses
import math

import numpy as np
import pytest
import torch

from models import geometry as G
from models.errors import ConfigError, ShapeError, StoppedError, WeightsError
from models.mapper import MapperConfig, MappingEncoder, embed_images, save_mapper
from models.reloc import (
    BruteForceIndex,
    EmbeddingIndex,
    KeyframeSet,
    LooseRelocConfig,
    PairMotion,
    intersect_rays,
    load_reloc_head,
    matrix_to_rotation_6d,
    pose_features,
    relocalize_loose,
    relocalize_tight,
    rotation_6d_to_matrix,
    save_reloc_head,
    select_anchors,
    squared_norms,
)
from models.train.reloc_head import RelocHeadTrainConfig, train_reloc_head

SPACING_M = 1.5


class SmoothMap:
    """Keyframes on a curved 300 m drive whose embeddings are a smooth function of the pose.

    Random Fourier features of (x, z, heading) approximate a Gaussian kernel of ~5 m, so
    embedding distance grows with distance on the ground, as EDL trains the mapper to do.
    """

    def __init__(self, n: int = 200, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.W = rng.normal(size=(4, 64)) / np.array([[5.0], [5.0], [0.5], [0.5]])
        self.b = rng.uniform(0, 2 * np.pi, 64)
        self.s = np.arange(n) * SPACING_M
        self.poses = self.pose(self.s)
        self.embeddings = self.embed(self.poses)

    @staticmethod
    def pose(s: np.ndarray) -> np.ndarray:
        yaw = s / 80.0  # a gentle left-hand curve
        x, z = 80.0 * (1 - np.cos(yaw)), 80.0 * np.sin(yaw)
        R = G.so3_exp(np.stack([np.zeros_like(yaw), -yaw, np.zeros_like(yaw)], 1))
        return G.make_pose(R, np.stack([x, np.zeros_like(x), z], 1))

    def embed(self, poses: np.ndarray) -> np.ndarray:
        yaw = np.arctan2(poses[:, 0, 2], poses[:, 2, 2])
        f = np.stack([poses[:, 0, 3], poses[:, 2, 3], np.cos(yaw), np.sin(yaw)], 1) @ self.W + self.b
        e = np.concatenate([np.sin(f), np.cos(f)], 1)
        return (e / np.linalg.norm(e, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def smooth_map() -> SmoothMap:
    return SmoothMap()


def kf_images(n: int) -> np.ndarray:
    """Keyframe images that say which keyframe they are: pixel (0, 0) holds the id."""
    imgs = np.zeros((n, 128, 416, 3), np.uint8)
    imgs[:, :, :, 0] = np.arange(n, dtype=np.uint8)[:, None, None]
    return imgs


class FixedPair:
    """Stands in for ``models.loops.pair_motion``: returns a known metric T_kf_query and records
    what it was given."""

    def __init__(self, T_rel: np.ndarray) -> None:
        self.T_rel = T_rel
        self.calls: list[tuple[int, np.ndarray, np.ndarray]] = []

    def __call__(
        self, keyframe_id: int, kf_image: np.ndarray, query_image: np.ndarray, *, equalized: bool = False
    ) -> PairMotion:
        self.calls.append((keyframe_id, kf_image, query_image))
        return PairMotion(T=self.T_rel, reason="ok")


# --------------------------------------------------------------------------- search


def test_brute_force_finds_the_right_ids():
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(50, 16)).astype(np.float32)
    ids = np.arange(50) * 7 + 1000  # database ids, not rows
    index = BruteForceIndex(emb, ids)
    assert isinstance(index, EmbeddingIndex)
    q = emb[[3, 41]] + rng.normal(size=(2, 16)).astype(np.float32) * 1e-3
    dist, got = index.search(q, 5)
    assert got[:, 0].tolist() == [ids[3], ids[41]]
    ref = np.linalg.norm(q[:, None] - emb[None], axis=-1)
    np.testing.assert_allclose(dist, np.sort(ref, axis=1)[:, :5], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got, ids[np.argsort(ref, axis=1)[:, :5]])
    d_all, ids_all = index.distances_to_all(q[0])
    np.testing.assert_allclose(d_all, ref[0], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(ids_all, ids)


def test_brute_force_takes_the_squared_norms_a_caller_keeps():
    rng = np.random.default_rng(3)
    emb = rng.normal(size=(30, 8)).astype(np.float32)
    kept = squared_norms(emb)
    np.testing.assert_allclose(kept, (emb.astype(np.float64) ** 2).sum(1), rtol=1e-12)
    q = rng.normal(size=(2, 8)).astype(np.float32)
    for a, b in zip(BruteForceIndex(emb, sq_norms=kept).search(q, 4), BruteForceIndex(emb).search(q, 4), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ShapeError, match=r"expected sq_norms \(30,\), got \(29,\)"):
        BruteForceIndex(emb, sq_norms=kept[:29])


def test_search_pads_when_k_exceeds_the_map():
    index = BruteForceIndex(np.eye(3, dtype=np.float32))
    dist, ids = index.search(np.eye(3, dtype=np.float32)[:1], 5)
    assert ids[0].tolist() == [0, 1, 2, -1, -1]
    assert dist[0, 0] == 0.0 and np.isinf(dist[0, 3:]).all()
    with pytest.raises(ShapeError, match=r"expected queries \(Q, 3\), got \(1, 4\)"):
        index.search(np.zeros((1, 4), np.float32), 1)


# --------------------------------------------------------------------------- loose


def test_near_duplicate_of_a_keyframe_is_an_inlier(smooth_map):
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings)
    q = smooth_map.embeddings[57] + np.random.default_rng(1).normal(size=128).astype(np.float32) * 1e-3
    res = relocalize_loose(kfs, query_embedding=q)
    assert res.keyframe_id == 57
    assert not res.is_outlier
    assert res.confidence > 0.9
    assert res.ratio is not None and res.ratio < 0.05
    assert res.method == "loose"
    np.testing.assert_array_equal(res.pose, smooth_map.poses[57])
    assert [c[0] for c in res.candidates][:1] == [57] and len(res.candidates) == 10
    assert all(a[1] <= b[1] for a, b in zip(res.candidates, res.candidates[1:], strict=False))


def test_frame_between_keyframes_matches_a_neighbour(smooth_map):
    # the Fig. 6 case: a frame that is not a keyframe
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings)
    pose = SmoothMap.pose(np.array([120.5 * SPACING_M]))
    res = relocalize_loose(kfs, query_embedding=smooth_map.embed(pose)[0])
    assert res.keyframe_id in (120, 121)
    assert not res.is_outlier and res.confidence > 0.5


def test_query_far_from_all_keyframes_is_an_outlier(smooth_map):
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings)
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = rng.normal(size=128).astype(np.float32)
        res = relocalize_loose(kfs, query_embedding=q / np.linalg.norm(q))
        assert res.is_outlier
        assert res.confidence < 0.5
        assert res.ratio is not None and res.ratio > 0.9


def test_two_places_that_look_alike_are_flagged(smooth_map):
    # perceptual aliasing: the query is equally like keyframes 20 and 150, 195 m apart
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings)
    q = smooth_map.embeddings[20] + smooth_map.embeddings[150]
    res = relocalize_loose(kfs, query_embedding=q / np.linalg.norm(q))
    assert res.keyframe_id in (20, 150)
    assert res.is_outlier


def test_is_outlier_is_exactly_low_confidence(smooth_map):
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings)
    rng = np.random.default_rng(4)
    for k in range(20):
        t = k / 19
        q = (1 - t) * smooth_map.embeddings[k * 9] + t * rng.normal(size=128).astype(np.float32) * 0.1
        res = relocalize_loose(kfs, query_embedding=q)
        assert 0.0 <= res.confidence <= 1.0
        assert res.is_outlier == (res.confidence < 0.5)


def test_a_metric_refinement_composes_keyframe_pose_with_the_relative_pose(smooth_map):
    n = len(smooth_map.poses)
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings, images=kf_images(n))
    T_rel = G.make_pose(G.so3_exp(np.array([0.01, -0.05, 0.02])), [0.3, -0.1, 1.2])
    pair = FixedPair(T_rel)
    query_image = np.full((256, 832, 3), 200, np.uint8)  # not the service size: must be resized
    res = relocalize_loose(kfs, query_embedding=smooth_map.embeddings[33], query_image=query_image, pair_motion_fn=pair)
    assert res.method == "loose+vo"
    np.testing.assert_allclose(res.pose, smooth_map.poses[33] @ T_rel, atol=1e-12)
    # the composition order matters: T_rel @ T_kf is a different pose
    assert not np.allclose(res.pose, T_rel @ smooth_map.poses[33], atol=1e-3)
    ((kf_id, kf_img, q_img),) = pair.calls
    assert kf_id == 33
    assert kf_img.shape == q_img.shape == (128, 416, 3)
    assert kf_img[0, 0, 0] == 33  # the best keyframe's own image
    assert q_img[0, 0, 0] == 200


def test_an_implausible_pair_is_not_applied(smooth_map):
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings, images=kf_images(200))
    pair = FixedPair(G.make_pose(np.eye(3), [0.0, 0.0, 500.0]))
    res = relocalize_loose(
        kfs, query_embedding=smooth_map.embeddings[10], query_image=kf_images(11)[10], pair_motion_fn=pair
    )
    assert res.method == "loose"
    np.testing.assert_array_equal(res.pose, smooth_map.poses[10])


class TrueGeometry:
    """Stands in for ``models.loops.pair_motion``: what each keyframe-query pair shows, from the
    true poses (``metric``: the whole T, else the rotation and the direction only)."""

    def __init__(self, poses: np.ndarray, query: np.ndarray, metric: bool) -> None:
        self.poses, self.query, self.metric = poses, query, metric
        self.asked: list[int] = []

    def __call__(
        self, keyframe_id: int, kf_image: np.ndarray, query_image: np.ndarray, *, equalized: bool = False
    ) -> PairMotion:
        assert kf_image.shape == query_image.shape == (128, 416, 3)
        assert kf_image[0, 0, 0] == keyframe_id  # each keyframe's own image
        self.asked.append(keyframe_id)
        T = G.se3_inverse(self.poses[keyframe_id]) @ self.query
        if self.metric:
            return PairMotion(T=T, reason="ok")
        return PairMotion(R=T[:3, :3], t_unit=T[:3, 3] / np.linalg.norm(T[:3, 3]), reason="no road plane")


def _beside(pose: np.ndarray, right_m: float, ahead_m: float, yaw: float = 0.0) -> np.ndarray:
    """A camera ``right_m`` to the right of ``pose`` and ``ahead_m`` ahead, turned by ``yaw``."""
    return pose @ G.make_pose(G.so3_exp(np.array([0.0, yaw, 0.0])), [right_m, 0.0, ahead_m])


def _straight_road(smooth_map: SmoothMap, n: int = 60) -> tuple[np.ndarray, KeyframeSet]:
    """Keyframes every 1.5 m along a straight road (the camera looking along it), with the
    smooth map's first embeddings, so that a keyframe's nearest ones are its neighbours."""
    poses = G.make_pose(np.repeat(np.eye(3)[None], n, 0), np.stack([np.zeros(n), np.zeros(n), 1.5 * np.arange(n)], 1))
    return poses, KeyframeSet(poses=poses, embeddings=smooth_map.embeddings[:n], images=kf_images(n))


def test_a_query_from_another_lane_is_placed_where_two_keyframes_directions_meet(smooth_map):
    straight, kfs = _straight_road(smooth_map)
    query = _beside(straight[20], -2.6, 0.3, yaw=0.02)  # the lane to the left
    geometry = TrueGeometry(straight, query, metric=False)
    res = relocalize_loose(
        kfs, query_embedding=smooth_map.embeddings[20], query_image=kf_images(1)[0], pair_motion_fn=geometry
    )
    assert res.method == "loose+two-view"
    assert geometry.asked[0] == 20 and len(geometry.asked) == 2
    second = geometry.asked[1]
    assert 1.0 <= np.linalg.norm(straight[second][:3, 3] - straight[20][:3, 3]) <= 10.0
    np.testing.assert_allclose(res.pose, query, atol=1e-9)


def test_a_query_in_line_with_the_keyframes_keeps_the_keyframe_position(smooth_map):
    """A query on the road between two keyframes: the two rays are one line."""
    straight, kfs = _straight_road(smooth_map)
    query = _beside(straight[20], 0.0, 0.5, yaw=0.01)
    geometry = TrueGeometry(straight, query, metric=False)
    res = relocalize_loose(
        kfs, query_embedding=smooth_map.embeddings[20], query_image=kf_images(1)[0], pair_motion_fn=geometry
    )
    assert res.method == "loose+rotation"
    np.testing.assert_allclose(res.pose[:3, :3], query[:3, :3], atol=1e-9)  # the rotation is refined
    np.testing.assert_array_equal(res.pose[:3, 3], straight[20][:3, 3])  # the position is the keyframe's


def test_a_metric_pair_needs_no_second_keyframe(smooth_map):
    n = len(smooth_map.poses)
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings, images=kf_images(n))
    query = _beside(smooth_map.poses[50], 0.3, 1.0)
    geometry = TrueGeometry(smooth_map.poses, query, metric=True)
    res = relocalize_loose(
        kfs, query_embedding=smooth_map.embeddings[50], query_image=kf_images(1)[0], pair_motion_fn=geometry
    )
    assert res.method == "loose+vo" and geometry.asked == [50]
    np.testing.assert_allclose(res.pose, query, atol=1e-9)


def test_a_pair_that_tells_nothing_leaves_the_keyframe_pose(smooth_map):
    n = len(smooth_map.poses)
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings, images=kf_images(n))
    res = relocalize_loose(
        kfs,
        query_embedding=smooth_map.embeddings[12],
        query_image=kf_images(1)[0],
        pair_motion_fn=lambda i, a, b, equalized=False: PairMotion(reason="too few consistent correspondences"),
    )
    assert res.method == "loose"
    np.testing.assert_array_equal(res.pose, smooth_map.poses[12])


class PlaceGeometry:
    """Stands in for ``models.loops.pair_motion`` where only the keyframes near ``truth`` see
    the query's place: their pairs find a metric motion that ``support`` correspondences fit,
    every other pair finds nothing."""

    def __init__(self, poses: np.ndarray, truth: int, support: int = 800, near_m: float = 3.0) -> None:
        self.poses, self.truth, self.support, self.near_m = poses, truth, support, near_m
        self.asked: list[int] = []
        self.T_rel = G.make_pose(G.so3_exp(np.array([0.0, 0.01, 0.0])), [0.2, 0.0, 0.8])

    def __call__(
        self, keyframe_id: int, kf_image: np.ndarray, query_image: np.ndarray, *, equalized: bool = False
    ) -> PairMotion:
        assert kf_image[0, 0, 0] == keyframe_id
        self.asked.append(keyframe_id)
        gap = np.linalg.norm(self.poses[keyframe_id, :3, 3] - self.poses[self.truth, :3, 3])
        if gap > self.near_m:
            return PairMotion(reason="too few consistent correspondences")
        return PairMotion(T=self.T_rel, reason="ok", support=self.support)


def _aliased(smooth_map: SmoothMap) -> tuple[KeyframeSet, np.ndarray]:
    """The smooth map with its images, and a query equally like keyframes 20 and 150 (195 m
    apart), a little more like 20: the outlier test flags it."""
    n = len(smooth_map.poses)
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings, images=kf_images(n))
    q = 1.02 * smooth_map.embeddings[20] + smooth_map.embeddings[150]
    return kfs, q / np.linalg.norm(q)


def test_a_flagged_match_whose_pair_fails_is_answered_by_the_place_whose_pair_holds(smooth_map):
    kfs, q = _aliased(smooth_map)
    geometry = PlaceGeometry(smooth_map.poses, truth=150)
    res = relocalize_loose(kfs, query_embedding=q, query_image=kf_images(1)[0], pair_motion_fn=geometry)
    first = geometry.asked[0]
    assert abs(first - 20) <= 2  # the embedding's best is the look-alike place
    # the next place is a keyframe near 150, not a neighbour of the best
    assert abs(res.keyframe_id - 150) <= 2 and res.method == "loose+vo"
    np.testing.assert_allclose(res.pose, smooth_map.poses[res.keyframe_id] @ geometry.T_rel, atol=1e-12)
    assert res.places_verified == len(geometry.asked) >= 2
    assert all(
        np.linalg.norm(smooth_map.poses[a, :3, 3] - smooth_map.poses[b, :3, 3]) > 5.0
        for i, a in enumerate(geometry.asked)
        for b in geometry.asked[:i]
    )
    # the answer is not the embedding's first: still flagged, with its own distance
    assert res.is_outlier and res.distance > float(np.linalg.norm(smooth_map.embeddings[first] - q)) - 1e-6
    assert res.distance == pytest.approx(float(np.linalg.norm(smooth_map.embeddings[res.keyframe_id] - q)), rel=1e-5)
    assert res.candidates[0][0] == first  # the candidates keep the embedding's order


def test_a_flagged_match_whose_pair_holds_weakly_keeps_its_place_unless_another_holds_better(smooth_map):
    kfs, q = _aliased(smooth_map)
    T_rel = G.make_pose(np.eye(3), [0.1, 0.0, 0.5])
    # every place's pair holds on 300 correspondences, under the 500 a flagged match needs; the
    # best's on as many (a tie: it stays), on more, and on fewer (the next place wins)
    for support_at_best, stays in ((300, True), (400, True), (250, False)):
        asked: list[int] = []

        def pairs(
            i: int,
            a: np.ndarray,
            b: np.ndarray,
            s: int = support_at_best,
            asked: list[int] = asked,
            *,
            equalized: bool = False,
        ) -> PairMotion:
            asked.append(i)
            return PairMotion(T=T_rel, reason="ok", support=s if len(asked) == 1 else 300)

        res = relocalize_loose(kfs, query_embedding=q, query_image=kf_images(1)[0], pair_motion_fn=pairs)
        assert res.is_outlier and res.places_verified == len(asked) == 3
        assert (res.keyframe_id == asked[0]) == stays, (support_at_best, asked, res.keyframe_id)
        np.testing.assert_allclose(res.pose, smooth_map.poses[res.keyframe_id] @ T_rel, atol=1e-12)


def test_a_flagged_match_whose_pair_holds_strongly_asks_no_other_place(smooth_map):
    kfs, q = _aliased(smooth_map)
    geometry = PlaceGeometry(smooth_map.poses, truth=20, support=500)
    res = relocalize_loose(kfs, query_embedding=q, query_image=kf_images(1)[0], pair_motion_fn=geometry)
    assert res.is_outlier and len(geometry.asked) == 1 == res.places_verified
    assert abs(res.keyframe_id - 20) <= 2 and res.method == "loose+vo"


def test_a_match_that_passes_and_whose_pair_holds_asks_no_other_place(smooth_map):
    n = len(smooth_map.poses)
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings, images=kf_images(n))
    geometry = PlaceGeometry(smooth_map.poses, truth=60)
    res = relocalize_loose(
        kfs, query_embedding=smooth_map.embeddings[60], query_image=kf_images(1)[0], pair_motion_fn=geometry
    )
    assert geometry.asked == [60] and res.places_verified == 1 and not res.is_outlier


def test_a_passing_match_whose_pair_tells_nothing_is_checked_against_other_places(smooth_map):
    n = len(smooth_map.poses)
    kfs = KeyframeSet(poses=smooth_map.poses, embeddings=smooth_map.embeddings, images=kf_images(n))
    geometry = PlaceGeometry(smooth_map.poses, truth=150)  # no place near 60 holds
    res = relocalize_loose(
        kfs, query_embedding=smooth_map.embeddings[60], query_image=kf_images(1)[0], pair_motion_fn=geometry
    )
    # the next places are asked; none near 150 is among them, so the best stays, unrefined
    assert res.places_verified == 3 == len(geometry.asked) and res.keyframe_id == 60 and res.method == "loose"
    off = relocalize_loose(
        kfs,
        query_embedding=smooth_map.embeddings[60],
        query_image=kf_images(1)[0],
        pair_motion_fn=PlaceGeometry(smooth_map.poses, truth=150),
        conf=LooseRelocConfig(verify_places=0),
    )
    assert off.places_verified == 1 and off.keyframe_id == 60


def test_rays_meet_where_they_should_and_not_when_parallel_or_behind():
    c1, c2 = np.zeros(3), np.array([2.0, 0.0, 0.0])
    target = np.array([1.0, 0.0, 5.0])
    d1, d2 = target - c1, target - c2
    met = intersect_rays(c1, d1 / np.linalg.norm(d1), c2, d2 / np.linalg.norm(d2), 10.0)
    assert met is not None
    np.testing.assert_allclose(met[0], target, atol=1e-12)
    assert met[1] < 1e-12
    ahead = np.array([0.0, 0.0, 1.0])
    assert intersect_rays(c1, ahead, c2, ahead, 10.0) is None  # parallel
    assert intersect_rays(c1, ahead, c2, -ahead, 10.0) is None  # antiparallel: in line
    away1, away2 = -d1 / np.linalg.norm(d1), -d2 / np.linalg.norm(d2)
    assert intersect_rays(c1, away1, c2, away2, 10.0) is None  # their lines meet behind both
    # two rays 0.3 m apart at their closest: the midpoint, and the gap
    met = intersect_rays(c1, d1 / np.linalg.norm(d1), c2 + np.array([0.0, 0.3, 0.0]), d2 / np.linalg.norm(d2), 10.0)
    assert met is not None and abs(met[1] - 0.3) < 1e-9


class SampledIndex:
    """A plug-in index like the service's: its own ids, and a sample for the distance profile."""

    def __init__(self, embeddings: np.ndarray, ids: np.ndarray) -> None:
        self.inner = BruteForceIndex(embeddings, ids)
        self.searches = 0

    def __len__(self) -> int:
        return len(self.inner)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        self.searches += 1
        return self.inner.search(queries, k)

    def distances_to_all(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, ids = self.inner.distances_to_all(query)
        return d[::2], ids[::2]


def test_a_plugged_index_with_database_ids(smooth_map):
    ids = 5000 + 3 * np.arange(200)
    shuffle = np.random.default_rng(0).permutation(200)  # rows need not be sorted by id
    kfs = KeyframeSet(poses=smooth_map.poses[shuffle], ids=ids[shuffle])  # no embeddings held
    index = SampledIndex(smooth_map.embeddings, ids)
    res = relocalize_loose(kfs, query_embedding=smooth_map.embeddings[77], index=index)
    assert index.searches == 1
    assert res.keyframe_id == ids[77]
    np.testing.assert_array_equal(res.pose, smooth_map.poses[77])
    assert not res.is_outlier
    with pytest.raises(ConfigError, match="pass an EmbeddingIndex"):
        relocalize_loose(kfs, query_embedding=smooth_map.embeddings[77])


def test_a_sampled_distribution_still_finds_the_nearest_other_place(smooth_map):
    """The ratio test's nearest far keyframe comes from the search where the distance sample
    misses it: a look-alike of the query at another place, outside the sample, still flags it."""
    emb = smooth_map.embeddings.copy()
    u = np.ones(emb.shape[1], np.float32) / np.sqrt(emb.shape[1])
    q = emb[40] + 0.05 * u
    gaps = np.linalg.norm(smooth_map.poses[:, :3, 3] - smooth_map.poses[40, :3, 3], axis=1)
    odd = np.arange(1, len(emb), 2)  # SampledIndex leaves odd rows out of its sample
    lookalike = int(odd[np.argmax(gaps[odd])])
    emb[lookalike] = emb[40] + 0.1025 * u  # 5 % farther from the query than the true place
    ids = np.arange(len(emb))
    kfs = KeyframeSet(poses=smooth_map.poses, ids=ids)
    exact = relocalize_loose(kfs, query_embedding=q, index=BruteForceIndex(emb, ids))
    sampled = relocalize_loose(kfs, query_embedding=q, index=SampledIndex(emb, ids))
    assert exact.keyframe_id == sampled.keyframe_id == 40
    assert exact.ratio == pytest.approx(1 / 1.05, rel=1e-3) and exact.is_outlier
    assert sampled.ratio == pytest.approx(exact.ratio) and sampled.is_outlier
    assert len(sampled.candidates) == LooseRelocConfig().k  # the wider search is not returned


def test_keyframe_set_says_which_ids_it_holds():
    kfs = KeyframeSet(poses=SmoothMap.pose(np.arange(4) * 1.5), ids=np.array([40, 10, 30, 20]))
    np.testing.assert_array_equal(kfs.has(np.array([[10, 11], [40, 50]])), [[True, False], [True, False]])
    np.testing.assert_array_equal(kfs.rows(np.array([20, 40])), [3, 0])
    with pytest.raises(ConfigError, match=r"\[11\]"):
        kfs.rows(np.array([10, 11]))
    empty = KeyframeSet(poses=np.zeros((0, 4, 4)), ids=np.zeros(0, np.int64))
    assert not empty.has(np.array([1])).any()


def test_small_map_cannot_judge_and_says_so():
    poses = SmoothMap.pose(np.arange(3) * 1.5)
    emb = np.eye(3, 8, dtype=np.float32)
    res = relocalize_loose(KeyframeSet(poses=poses, embeddings=emb), query_embedding=emb[1])
    assert res.keyframe_id == 1
    assert res.ratio is None and res.z_score is None
    assert res.confidence == 0.5 and not res.is_outlier


def test_query_image_is_embedded_with_the_encoder():
    torch.manual_seed(0)
    enc = MappingEncoder(MapperConfig(image_width=104, image_height=32, latent_dim=16, channels=(8, 16, 16, 32)))
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (12, 128, 416, 3), dtype=np.uint8)
    kfs = KeyframeSet(poses=SmoothMap.pose(np.arange(12) * 1.5), embeddings=embed_images(enc, imgs), images=imgs)
    res = relocalize_loose(kfs, query_image=imgs[7], encoder=enc)
    assert res.keyframe_id == 7 and res.distance < 1e-4
    with pytest.raises(ConfigError, match="needs query_embedding"):
        relocalize_loose(kfs, query_image=imgs[7])


def test_keyframe_set_checks():
    with pytest.raises(ShapeError, match=r"expected poses \(N, 4, 4\)"):
        KeyframeSet(poses=np.zeros((3, 3, 4)))
    with pytest.raises(ConfigError, match="unique"):
        KeyframeSet(poses=np.tile(np.eye(4), (2, 1, 1)), ids=np.array([4, 4]))
    kfs = KeyframeSet(poses=np.tile(np.eye(4), (2, 1, 1)), ids=np.array([9, 4]))
    with pytest.raises(ConfigError, match=r"\[5\] are not in the keyframe set"):
        kfs.rows(np.array([4, 5]))


# --------------------------------------------------------------------------- tight


def test_6d_rotation_round_trip_and_orthonormality():
    R = torch.from_numpy(G.so3_exp(np.random.default_rng(0).normal(size=(20, 3)))).float()
    torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-5, rtol=0)
    M = rotation_6d_to_matrix(torch.randn(50, 6))
    torch.testing.assert_close(M @ M.transpose(1, 2), torch.eye(3).expand(50, 3, 3), atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(M), torch.ones(50), atol=1e-5)


@pytest.fixture(scope="module")
def fitted_head(smooth_map):
    torch.manual_seed(0)
    idx = np.arange(0, 200, 2)  # every other keyframe: 3 m spacing, 150 m of road
    conf = RelocHeadTrainConfig(steps=400, batch_size=100, hidden=(128, 128))  # full batch: fewer, cheaper steps
    return train_reloc_head(smooth_map.embeddings[idx], smooth_map.poses[idx], conf), idx


def test_tight_head_fits_a_smooth_map_and_interpolates(smooth_map, fitted_head):
    head, idx = fitted_head
    # held out: the keyframes between the training ones, and points halfway between those
    s = np.concatenate([smooth_map.s[idx[:-1] + 1], smooth_map.s[idx[:-1]] + 0.75])
    truth = SmoothMap.pose(s)
    pred = relocalize_tight(head, smooth_map.embed(truth))
    assert pred.shape == (len(s), 4, 4)
    pos_err = np.linalg.norm(pred[:, :3, 3] - truth[:, :3, 3], axis=1)
    rot_err = np.degrees(G.rotation_angle(np.swapaxes(pred[:, :3, :3], 1, 2) @ truth[:, :3, :3]))
    # the training keyframes are 3 m apart; the route is 300 m long
    assert np.median(pos_err) < 0.75, np.median(pos_err)
    assert np.percentile(pos_err, 95) < 2.0, np.percentile(pos_err, 95)
    assert np.median(rot_err) < 1.0 and rot_err.max() < 5.0
    np.testing.assert_allclose(pred[:, 3], np.tile([0.0, 0, 0, 1], (len(s), 1)))
    assert relocalize_tight(head, smooth_map.embed(truth[:1])[0]).shape == (4, 4)


def test_tight_head_checkpoint_round_trip(fitted_head, smooth_map, tmp_path):
    head, _ = fitted_head
    path = save_reloc_head(head, tmp_path / "head.pt", {"mapper_version": "abc123def456"})
    back = load_reloc_head(path)
    q = smooth_map.embeddings[:5]
    np.testing.assert_array_equal(relocalize_tight(back, q), relocalize_tight(head, q))
    assert back.config == head.config
    torch.testing.assert_close(back.anchor_positions, head.anchor_positions, rtol=0, atol=0)
    assert float(back.anchor_scale) == float(head.anchor_scale) == 10.0
    assert relocalize_tight(back, q[0], encoder_version="abc123def456").shape == (4, 4)
    with pytest.raises(WeightsError, match="trained on mapper abc123def456"):
        relocalize_tight(back, q[0], encoder_version="000000000000")


def test_reloc_head_loader_refuses_the_old_format(fitted_head, tmp_path):
    """Format 1 was a plain regressor: loading its weights into the anchor head would answer nonsense."""
    head, _ = fitted_head
    path = save_reloc_head(head, tmp_path / "head.pt")
    payload = torch.load(path, weights_only=True)
    payload["format"] = 1
    torch.save(payload, path)
    with pytest.raises(WeightsError, match=r"format 1.*retrain"):
        load_reloc_head(path)


def test_anchors_cover_the_map_in_position_and_heading():
    rng = np.random.default_rng(0)
    fwd = SmoothMap.pose(np.arange(0, 300, 1.5))
    back = fwd.copy()
    back[:, :3, :3] = fwd[:, :3, :3] @ G.so3_exp(np.array([0.0, np.pi, 0.0]))  # the same road, driven back
    poses = np.concatenate([fwd, back])
    anchors, spacing = select_anchors(poses, 10.0, 1000)
    assert spacing == 10.0
    X = pose_features(poses, 10.0)
    d = np.linalg.norm(X[:, None] - X[anchors][None], axis=2).min(1)
    assert d.max() <= 10.0
    # both directions get anchors of their own: a position-only anchor would average the headings
    assert (anchors < len(fwd)).sum() >= 15 and (anchors >= len(fwd)).sum() >= 15
    np.testing.assert_array_equal(select_anchors(poses, 10.0, 1000)[0], anchors)  # deterministic
    capped, wider = select_anchors(poses, 10.0, 8)
    assert len(capped) == 8 and wider > 10.0
    d8 = np.linalg.norm(X[:, None] - X[capped][None], axis=2).min(1)
    assert np.isclose(d8.max(), wider)
    with pytest.raises(ConfigError):
        select_anchors(poses[rng.permutation(len(poses))], 0.0, 8)


def test_tight_head_tells_the_two_directions_of_a_road_apart():
    world = SmoothMap()
    fwd = SmoothMap.pose(np.arange(0, 300, 3.0))
    turn = G.so3_exp(np.array([0.0, np.pi, 0.0]))
    back = fwd.copy()
    back[:, :3, :3] = fwd[:, :3, :3] @ turn
    poses = np.concatenate([fwd, back])
    conf = RelocHeadTrainConfig(steps=600, batch_size=100, hidden=(128, 128))
    head = train_reloc_head(world.embed(poses), poses, conf)
    q = SmoothMap.pose(np.arange(1.5, 290, 6.0))
    q_back = q.copy()
    q_back[:, :3, :3] = q[:, :3, :3] @ turn
    for truth in (q, q_back):
        pred = relocalize_tight(head, world.embed(truth))
        rot_err = np.degrees(G.rotation_angle(np.swapaxes(pred[:, :3, :3], 1, 2) @ truth[:, :3, :3]))
        pos_err = np.linalg.norm(pred[:, :3, 3] - truth[:, :3, 3], axis=1)
        assert np.median(rot_err) < 2.0 and np.percentile(rot_err, 90) < 10.0, rot_err
        assert np.median(pos_err) < 1.5, pos_err


def test_reloc_head_loader_rejects_other_files(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        load_reloc_head(tmp_path / "none.pt")
    mapper = save_mapper(MappingEncoder(MapperConfig(latent_dim=8, channels=(8, 16, 16, 16))), tmp_path / "m.pt")
    with pytest.raises(WeightsError, match="not a reloc head checkpoint"):
        load_reloc_head(mapper)
    (tmp_path / "junk.pt").write_text("junk")
    with pytest.raises(WeightsError, match="not a readable"):
        load_reloc_head(tmp_path / "junk.pt")


def test_loose_config_is_checked():
    with pytest.raises(ConfigError):
        LooseRelocConfig(k=0)
    assert math.isclose(LooseRelocConfig().ratio_max, 0.8)


def test_training_a_head_leaves_the_process_rng_alone_and_is_deterministic(smooth_map):
    """The service trains heads while other requests run: a global torch.manual_seed would
    change every other caller's random stream."""
    idx = np.arange(0, 40, 2)
    conf = RelocHeadTrainConfig(steps=20, batch_size=20, hidden=(16,))
    torch.manual_seed(1234)
    expected = torch.rand(3)
    torch.manual_seed(1234)
    first = train_reloc_head(smooth_map.embeddings[idx], smooth_map.poses[idx], conf)
    assert torch.equal(torch.rand(3), expected)
    second = train_reloc_head(smooth_map.embeddings[idx], smooth_map.poses[idx], conf)
    for a, b in zip(first.state_dict().values(), second.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_head_training_stops_when_asked(smooth_map):
    """A worker that shuts down must not sit out a whole training run."""
    idx = np.arange(0, 40, 2)
    conf = RelocHeadTrainConfig(steps=2000, batch_size=20, hidden=(16,))
    asked = []

    def stop_after_two_looks() -> bool:
        asked.append(1)
        return len(asked) >= 2

    with pytest.raises(StoppedError, match="stopped at step 50 of 2000"):
        train_reloc_head(smooth_map.embeddings[idx], smooth_map.poses[idx], conf, should_stop=stop_after_two_looks)
    assert len(asked) == 2


def test_a_query_whose_pair_needed_equalized_images_sends_its_later_pairs_straight_to_them(smooth_map):
    """Each pair after one that found its correspondences only on equalized images (a query
    under other light than the map's) is told so, on both paths that ask more pairs: the
    second keyframe's and the other places'; where none needed them, none is told."""
    straight, line = _straight_road(smooth_map)
    lane = _beside(straight[20], -2.6, 0.3, yaw=0.02)
    aliased, q = _aliased(smooth_map)
    cases = (
        (line, smooth_map.embeddings[20], lambda: TrueGeometry(straight, lane, metric=False), "loose+two-view"),
        (aliased, q, lambda: PlaceGeometry(smooth_map.poses, truth=150), "loose+vo"),
    )
    for kfs, embedding, make, method in cases:
        for dark in (False, True):
            geometry, hints, found = make(), [], []

            def pair(
                i: int,
                a: np.ndarray,
                b: np.ndarray,
                *,
                equalized: bool = False,
                geometry=geometry,
                hints=hints,
                found=found,
                dark=dark,
            ) -> PairMotion:
                hints.append(equalized)
                m = geometry(i, a, b)
                found.append(m.found)
                # in the dark, a pair at the right place finds its correspondences equalized
                return dataclasses.replace(m, equalized=dark and m.found)

            res = relocalize_loose(kfs, query_embedding=embedding, query_image=kf_images(1)[0], pair_motion_fn=pair)
            assert res.method == method and len(hints) >= 2, (method, hints)
            assert hints == [dark and any(found[:k]) for k in range(len(hints))], (method, dark, hints, found)
            assert any(hints) == dark, (method, dark, hints, found)
