"""Loop closure's three stages on real renders: candidates, geometric verification, consistency."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from models.data.kitti import KittiSequence
from models.data.synth.generate import generate_sequence
from models.geometry import make_pose, rotation_angle, se3_inverse, so3_exp
from models.loops import (
    NO_ROAD,
    RELOC_PAIR_CONFIG,
    KeyframeTable,
    LoopConfig,
    LoopHypothesis,
    consistent_groups,
    pair_motion,
    place_candidates,
    session_neighbour,
    two_view_verification,
    verify_relative_pose,
)
from models.reloc import KeyframeSet, relocalize_loose
from models.vo import VisualOdometry
from tests.utils.service import weights_dir


@pytest.fixture(scope="module")
def two_passes(tmp_path_factory: pytest.TempPathFactory) -> tuple[KittiSequence, KittiSequence]:
    """A procedural street driven twice through one world, with other exposure and noise."""
    root = tmp_path_factory.mktemp("passes")
    for seq, photo in (("00", None), ("01", 5)):
        generate_sequence(
            root, seq, frames=80, width=416, height=128, seed=12, photometric=True, photo_seed=photo, progress=False
        )
    return KittiSequence.open(root, "00"), KittiSequence.open(root, "01")


@pytest.fixture(scope="module")
def flow():  # type: ignore[no-untyped-def]
    return VisualOdometry.from_checkpoint(weights_dir() / "vo.pt", mode="geometric").flow


def _rgb(seq: KittiSequence, i: int) -> np.ndarray:
    import cv2

    return np.ascontiguousarray(cv2.imread(str(seq.image_paths[i]))[:, :, ::-1])


def test_verification_recovers_the_metric_pose_of_a_revisit(two_passes, flow) -> None:  # type: ignore[no-untyped-def]
    first, second = two_passes
    gt1, gt2 = first.require_poses(), second.require_poses()
    errors = []
    for i, j in ((20, 21), (40, 42), (55, 54), (30, 30)):
        v = verify_relative_pose(flow, _rgb(first, i), _rgb(second, j), first.intrinsics, 1.65, LoopConfig())
        assert v.accepted, (i, j, v.reason, v.stats)
        truth = se3_inverse(gt1[i]) @ gt2[j]
        baseline = float(np.linalg.norm(truth[:3, 3]))
        errors.append(float(np.linalg.norm(v.T_a_b[:3, 3] - truth[:3, 3])) / (0.1 + 0.1 * baseline))
        assert np.degrees(rotation_angle(v.T_a_b[:3, :3].T @ truth[:3, :3])) < 0.5
    # metric: the road plane gives the scale, within 10 cm + 10 % of the baseline
    assert max(errors) < 1.0, errors


def test_verification_without_the_flow_back_computes_one_direction_and_keeps_more_points(two_passes, flow) -> None:  # type: ignore[no-untyped-def]
    first, second = two_passes
    calls: list[int] = []

    def forward_only(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        calls.append(len(a))
        return flow(a, b)

    a, b = _rgb(first, 40), _rgb(second, 42)
    both = verify_relative_pose(flow, a, b, first.intrinsics, 1.65, LoopConfig())
    one = verify_relative_pose(forward_only, a, b, first.intrinsics, 1.65, LoopConfig(fb_check=False))
    assert calls == [1]  # the estimator has no forward_backward: one direction, asked once
    assert one.accepted and both.accepted
    assert one.stats["points"] > both.stats["points"]  # nothing is dropped for its round trip
    truth = se3_inverse(first.require_poses()[40]) @ second.require_poses()[42]
    assert np.linalg.norm(one.T_a_b[:3, 3] - truth[:3, 3]) < 0.5


@pytest.fixture(scope="module")
def dusk_pass(tmp_path_factory: pytest.TempPathFactory) -> KittiSequence:
    """``two_passes``' street driven again at dusk: the light, not the place, changed."""
    root = tmp_path_factory.mktemp("dusk")
    generate_sequence(
        root,
        "02",
        frames=80,
        width=416,
        height=128,
        seed=12,
        photometric=True,
        photo_seed=5,
        progress=False,
        condition="dusk",
    )
    return KittiSequence.open(root, "02")


def test_equalized_images_let_a_pair_under_other_light_find_its_motion(two_passes, dusk_pass, flow) -> None:  # type: ignore[no-untyped-def]
    day, gt_day, gt_dusk = two_passes[0], two_passes[0].require_poses(), dusk_pass.require_poses()
    pairs = ((20, 21), (40, 42), (55, 54), (30, 30), (10, 12), (65, 66))
    found = {False: 0, True: 0}
    for equalize in (False, True):
        conf = dataclasses.replace(RELOC_PAIR_CONFIG, equalize=equalize)
        for i, j in pairs:
            v = verify_relative_pose(flow, _rgb(day, i), _rgb(dusk_pass, j), day.intrinsics, 1.65, conf)
            found[equalize] += v.motion is not None
            if v.accepted:
                truth = se3_inverse(gt_day[i]) @ gt_dusk[j]
                assert np.linalg.norm(v.T_a_b[:3, 3] - truth[:3, 3]) < 0.5, (equalize, i, j)
                assert np.degrees(rotation_angle(v.T_a_b[:3, :3].T @ truth[:3, :3])) < 0.5, (equalize, i, j)
    # as taken, the dark frames close almost no round trip with the day's
    assert found[False] <= 1 and found[True] >= 4, found
    # a pair whose correspondences close as taken is not asked again: the same answer
    a, b = _rgb(day, 40), _rgb(two_passes[1], 42)
    now = verify_relative_pose(flow, a, b, day.intrinsics, 1.65, RELOC_PAIR_CONFIG)
    taken = verify_relative_pose(
        flow, a, b, day.intrinsics, 1.65, dataclasses.replace(RELOC_PAIR_CONFIG, equalize=False)
    )
    assert now.accepted and now.stats["equalized"] == 0.0
    np.testing.assert_array_equal(now.T_a_b, taken.T_a_b)


class CountedFlow:
    """The service's flow, counting the image pairs it is asked for."""

    def __init__(self, flow) -> None:  # type: ignore[no-untyped-def]
        self.flow, self.pairs = flow, 0

    def __call__(self, images1: np.ndarray, images2: np.ndarray) -> np.ndarray:
        self.pairs += len(images1)
        return self.flow(images1, images2)

    def forward_backward(self, images1: np.ndarray, images2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.pairs += 2 * len(images1)
        return self.flow.forward_backward(images1, images2)


def test_a_pair_told_its_query_needed_equalized_images_goes_straight_to_them(two_passes, dusk_pass, flow) -> None:  # type: ignore[no-untyped-def]
    day = two_passes[0]
    counted = CountedFlow(flow)
    fallback = pair_motion(counted, _rgb(day, 40), _rgb(dusk_pass, 42), day.intrinsics, 1.65)
    # as taken too few correspondences closed: the flow both ways, then both ways equalized
    assert fallback.found and fallback.equalized and counted.pairs == 4, (fallback, counted.pairs)
    counted.pairs = 0
    straight = pair_motion(counted, _rgb(day, 40), _rgb(dusk_pass, 42), day.intrinsics, 1.65, equalized=True)
    assert counted.pairs == 2 and straight.equalized and straight.support == fallback.support
    for a, b in ((straight.T, fallback.T), (straight.R, fallback.R)):
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a, b)
    # a pair under one light closes as taken: it does not claim the equalized images
    same = pair_motion(counted, _rgb(day, 40), _rgb(two_passes[1], 42), day.intrinsics, 1.65)
    assert same.found and not same.equalized
    # and the loop closer, which never equalizes, ignores the hint
    counted.pairs = 0
    verify_relative_pose(
        counted, _rgb(day, 40), _rgb(dusk_pass, 42), day.intrinsics, 1.65, LoopConfig(), equalized=True
    )
    assert counted.pairs == 2


def test_verification_rejects_look_alike_places(two_passes, flow) -> None:  # type: ignore[no-untyped-def]
    first, second = two_passes
    gt = first.require_poses()
    # equalized too (the service's worker): a look-alike pair that fails as taken runs again,
    # on a looser round trip, and must still fail
    for conf in (LoopConfig(), LoopConfig(equalize=True)):
        for i, j in ((5, 45), (10, 70), (25, 60)):
            assert np.linalg.norm(gt[i][:3, 3] - gt[j][:3, 3]) > 25  # different places of one procedural street
            v = verify_relative_pose(flow, _rgb(first, i), _rgb(second, j), first.intrinsics, 1.65, conf)
            assert not v.accepted, (conf.equalize, i, j, v.stats)
            assert v.stats["equalized"] == float(conf.equalize), v.stats  # the pair closed too few as taken
            assert v.reason != "ok" and v.T_a_b is None


@pytest.fixture(scope="module")
def other_lane(tmp_path_factory: pytest.TempPathFactory) -> KittiSequence:
    """The first pass's street driven 2.6 m to the left, with other exposure and noise."""
    root = tmp_path_factory.mktemp("lane")
    generate_sequence(
        root, "00", frames=80, width=416, height=128, seed=12, photometric=True, photo_seed=6, lateral_offset_m=-2.6
    )
    return KittiSequence.open(root, "00")


def test_relocalization_from_another_lane_finds_the_lane(two_passes, other_lane, flow) -> None:  # type: ignore[no-untyped-def]
    """The refinement's real geometry on real renders: the keyframe alone is a lane (2.6 m) off."""
    first, _ = two_passes
    gt, truth = first.require_poses(), other_lane.require_poses()
    kf = np.arange(0, 80, 2)
    # retrieval as a perfect encoder would answer it: the embedding is the position
    keyframes = KeyframeSet(
        poses=gt[kf], embeddings=gt[kf, :3, 3].astype(np.float32), images=[_rgb(first, int(i)) for i in kf]
    )
    intr = first.intrinsics
    answers = []
    for j in (21, 37, 50, 63):
        res = relocalize_loose(
            keyframes,
            query_embedding=truth[j, :3, 3].astype(np.float32),
            query_image=_rgb(other_lane, j),
            pair_motion_fn=lambda i, a, b, equalized=False: pair_motion(flow, a, b, intr, 1.65),
        )
        alone = float(np.linalg.norm(keyframes.pose(res.keyframe_id)[:3, 3] - truth[j, :3, 3]))
        err = float(np.linalg.norm(res.pose[:3, 3] - truth[j, :3, 3]))
        rot = float(np.degrees(rotation_angle(res.pose[:3, :3].T @ truth[j, :3, :3])))
        answers.append((res.method, round(alone, 2), round(err, 2), round(rot, 3)))
    assert all(a[1] > 2.0 for a in answers), answers  # the lane is what the keyframe alone misses
    refined = [a for a in answers if a[0] in ("loose+vo", "loose+two-view")]
    assert len(refined) >= 3, answers
    assert max(a[2] for a in refined) < 0.8, answers
    assert max(a[3] for a in answers if a[0] != "loose") < 0.5, answers


def test_pair_motion_gives_the_direction_where_no_road_gives_the_scale(two_passes, other_lane, flow) -> None:  # type: ignore[no-untyped-def]
    first, _ = two_passes
    gt, truth = first.require_poses(), other_lane.require_poses()
    for i in (20, 44):
        m = pair_motion(flow, _rgb(first, i), _rgb(other_lane, i), first.intrinsics, 1.65)
        T = se3_inverse(gt[i]) @ truth[i]
        assert m.R is not None or m.T is not None, m.reason
        R = m.T[:3, :3] if m.T is not None else m.R
        assert np.degrees(rotation_angle(R.T @ T[:3, :3])) < 0.5
        t_unit = m.T[:3, 3] / np.linalg.norm(m.T[:3, 3]) if m.T is not None else m.t_unit
        cos = float(t_unit @ T[:3, 3] / np.linalg.norm(T[:3, 3]))
        assert np.degrees(np.arccos(min(cos, 1.0))) < 3.0, (m.reason, t_unit, T[:3, 3])
    # a pair of two places tells nothing
    m = pair_motion(flow, _rgb(first, 5), _rgb(other_lane, 60), first.intrinsics, 1.65)
    assert m.T is None


def test_a_loop_a_lane_apart_is_placed_by_a_second_keyframe(two_passes, other_lane, flow) -> None:  # type: ignore[no-untyped-def]
    """Where the road gives no scale to a sideways baseline, the match's neighbour does (with the
    looser consistency check that such pairs need, which the loop closer keeps off by default)."""
    first, _ = two_passes
    gt, truth = first.require_poses(), other_lane.require_poses()
    conf = LoopConfig(fallback_fb_px=0.5)
    placed = []
    for a, b in ((20, 21), (36, 37), (52, 52), (64, 63)):
        v = verify_relative_pose(flow, _rgb(first, a), _rgb(other_lane, b), first.intrinsics, 1.65, conf)
        T_true = se3_inverse(gt[a]) @ truth[b]
        if v.accepted:  # the road was found: the metric pose as it always was
            assert np.linalg.norm(v.T_a_b[:3, 3] - T_true[:3, 3]) < 0.5
            continue
        if v.reason != NO_ROAD:
            continue
        n = a + 3  # about 2.5 m on along the first pass
        v_n = verify_relative_pose(flow, _rgb(first, n), _rgb(other_lane, b), first.intrinsics, 1.65, conf)
        w = two_view_verification(v, v_n, se3_inverse(gt[a]) @ gt[n], conf)
        if w.accepted:
            assert w.stats["two_view"] == 1.0
            placed.append(float(np.linalg.norm(w.T_a_b[:3, 3] - T_true[:3, 3])))
            # the rotation is the pair's own fit, as without the second keyframe
            assert np.degrees(rotation_angle(w.T_a_b[:3, :3].T @ T_true[:3, :3])) < 2.0
    assert len(placed) >= 2, placed
    # a lane (2.6 m) is what the keyframe alone would be off; the temporal consistency stage
    # is there for the odd pair that lands farther
    assert np.median(placed) < 0.8, placed


def test_session_neighbour_is_of_the_same_session_and_sees_the_same_way() -> None:
    n = 12
    sessions = np.array([1] * 6 + [2] * 6)
    poses = np.repeat(np.eye(4)[None], n, 0)
    poses[:6, 2, 3] = [0.0, 0.5, 2.0, 4.0, 20.0, 20.5]  # session 1 along z
    poses[6:, 2, 3] = [0.0, 1.5, 3.0, 4.5, 6.0, 7.5]  # session 2 beside it
    poses[3, :3, :3] = so3_exp(np.array([0.0, np.pi, 0.0]))  # session 1's 4 m keyframe looks back
    table = KeyframeTable(
        ids=np.arange(n),
        sessions=sessions,
        frame_index=np.array(list(range(6)) * 2),
        component=np.zeros(n, int),
        positions=poses[:, :3, 3],
    )
    conf = LoopConfig()
    # row 0: 0.5 m is too near, 4 m looks the other way, 20 m is too far: 2 m is the one
    assert session_neighbour(table, poses, 0, conf) == 2
    assert session_neighbour(table, poses, 4, conf) is None  # 0.5 m and 16 m or more away: none
    assert session_neighbour(table, poses, 6, conf) == 7  # its own session's, never session 1's


def _table(n: int, sessions: np.ndarray) -> KeyframeTable:
    positions = np.stack([np.zeros(n), np.zeros(n), np.arange(n) * 1.5], 1)
    return KeyframeTable(
        ids=np.arange(1, n + 1),
        sessions=sessions,
        frame_index=np.arange(n) * 2,
        component=sessions,
        positions=positions,
    )


def test_candidates_skip_the_temporal_neighbourhood_and_unremarkable_matches() -> None:
    n = 120
    table = _table(n, np.ones(n, dtype=np.int64))
    rng = np.random.default_rng(0)
    dist = 1.0 + 0.05 * rng.standard_normal(n)
    dist[100:110] = 0.1  # the query's own recent keyframes: always close, never a loop
    conf = LoopConfig()
    assert (
        place_candidates(query_id=111, query_session=1, query_frame=220, table=table, distances=dist, conf=conf) == []
    )
    dist[10] = 0.3  # a place 200 frames back that stands out from the rest of the map
    got = place_candidates(query_id=111, query_session=1, query_frame=220, table=table, distances=dist, conf=conf)
    assert [c.keyframe_id for c in got] == [11]
    dist[10] = 0.95  # as close as everything else: not evidence of a revisit
    assert (
        place_candidates(query_id=111, query_session=1, query_frame=220, table=table, distances=dist, conf=conf) == []
    )
    # another session's keyframe is a candidate however recent, and newer ids never are
    other = _table(n, np.r_[np.ones(100, dtype=np.int64), np.full(20, 2)])
    dist = 1.0 + 0.05 * rng.standard_normal(n)
    dist[105] = 0.2
    got = place_candidates(query_id=100, query_session=1, query_frame=198, table=other, distances=dist, conf=conf)
    assert got == []  # id 106 is newer than the query
    got = place_candidates(query_id=119, query_session=1, query_frame=198, table=other, distances=dist, conf=conf)
    assert [c.keyframe_id for c in got] == [106]


def _hypothesis(q: int, ordinal: int, offset: np.ndarray, yaw: float = 0.0) -> LoopHypothesis:
    """Query keyframe ``q`` driving along z, matched to a pass whose frame is shifted by ``offset``."""
    raw = make_pose(np.eye(3), np.array([0.0, 0.0, 1.5 * ordinal]))
    shift = make_pose(so3_exp(np.array([0.0, yaw, 0.0])), offset)
    return LoopHypothesis(
        query_id=q,
        query_session=2,
        query_ordinal=ordinal,
        match_id=1000 + q,
        match_session=1,
        T_match_query=np.eye(4),
        predicted=shift @ raw,
        query_raw=raw,
    )


def test_consistency_needs_several_agreeing_keyframes() -> None:
    conf = LoopConfig()
    offset = np.array([3.0, 0.0, 40.0])
    agreeing = [_hypothesis(q, q, offset + 0.05 * q) for q in range(3)]
    assert consistent_groups(agreeing, conf) == [[0, 1, 2]]
    assert consistent_groups(agreeing[:2], conf) == []  # two are not enough
    # a look-alike: one keyframe's match implies a frame 8 m away from its neighbours'
    liar = _hypothesis(3, 3, offset + np.array([8.0, 0.0, 0.0]))
    groups = consistent_groups([*agreeing, liar], conf)
    assert groups == [[0, 1, 2]]
    # a rotated alternative is not consistent either, and far-apart keyframes are not compared
    turned = [_hypothesis(q, q, offset, yaw=0.1 * q) for q in range(3)]
    assert consistent_groups(turned, conf) == []
    spread = [_hypothesis(q, 10 * q, offset) for q in range(3)]
    assert consistent_groups(spread, conf) == []


def test_loop_config_rejects_nonsense() -> None:
    with pytest.raises(ValueError, match="LoopConfig"):
        LoopConfig(consistency=0)


def test_table_checks_shapes() -> None:
    with pytest.raises(ValueError, match="positions"):
        KeyframeTable(
            ids=np.arange(3),
            sessions=np.zeros(3),
            frame_index=np.zeros(3),
            component=np.zeros(3),
            positions=np.zeros(3),
        )


def test_verification_takes_each_camera_s_own_intrinsics(two_passes, flow) -> None:  # type: ignore[no-untyped-def]
    """Another vehicle's camera with a longer lens: image b zoomed 1.1x about its centre."""
    import cv2

    from models.data.kitti import Intrinsics

    first, second = two_passes
    gt1, gt2 = first.require_poses(), second.require_poses()
    k = first.intrinsics
    zoom = 1.1
    Z = np.array([[zoom, 0, (1 - zoom) * k.cx], [0, zoom, (1 - zoom) * k.cy]])
    k_b = Intrinsics(k.fx * zoom, k.fy * zoom, k.cx, k.cy, k.width, k.height)
    right, ignored = [], []
    for i, j in ((22, 21), (41, 40), (56, 55)):  # b a frame behind: the zoom makes up part of the step
        image_b = cv2.warpAffine(_rgb(second, j), Z, (k.width, k.height), flags=cv2.INTER_LINEAR)
        truth = se3_inverse(gt1[i]) @ gt2[j]
        v = verify_relative_pose(flow, _rgb(first, i), image_b, k, 1.65, LoopConfig(), intrinsics_b=k_b)
        assert v.accepted, (i, j, v.reason, v.stats)
        right.append(float(np.degrees(rotation_angle(v.T_a_b[:3, :3].T @ truth[:3, :3]))))
        w = verify_relative_pose(flow, _rgb(first, i), image_b, k, 1.65, LoopConfig())
        ignored.append(np.inf if w.T_a_b is None else float(np.linalg.norm(w.T_a_b[:3, 3] - truth[:3, 3])))
        assert np.linalg.norm(v.T_a_b[:3, 3] - truth[:3, 3]) < 0.1 + 0.15 * np.linalg.norm(truth[:3, 3])
    assert max(right) < 0.5, right
    # with one camera's intrinsics for both, the geometry is wrong: rejected or far off
    assert min(ignored) > 0.3, ignored


def test_an_edge_placed_by_two_keyframes_is_trusted_less_in_translation_only():
    conf = LoopConfig()
    T = make_pose(np.eye(3), [2.0, 0.0, 3.0])

    def hypothesis(stats: dict[str, float]) -> LoopHypothesis:
        return LoopHypothesis(
            query_id=5,
            query_session=2,
            query_ordinal=0,
            match_id=1,
            match_session=1,
            T_match_query=T,
            predicted=T,
            query_raw=np.eye(4),
            stats=stats,
        )

    one, two = hypothesis({}), hypothesis({"two_view": 1.0})
    np.testing.assert_allclose(one.edge_sigmas(conf), conf.edge_sigmas(np.hypot(2.0, 3.0)))
    np.testing.assert_allclose(two.edge_sigmas(conf)[:3], one.edge_sigmas(conf)[:3])
    np.testing.assert_allclose(two.edge_sigmas(conf)[3:], conf.two_view_sigma_factor * one.edge_sigmas(conf)[3:])
