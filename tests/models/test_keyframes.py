import itertools
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models import geometry as G
from models.data.kitti import read_kitti_poses
from models.errors import ConfigError, ShapeError
from models.keyframes import KeyframeConfig, KeyframeSelector, select_keyframes
from tests.utils.paths import require_kitti00


def straight(n: int, step_m: float) -> np.ndarray:
    return G.make_pose(
        np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([np.zeros(n), np.zeros(n), np.arange(n) * step_m], 1)
    )


def turning_on_the_spot(n: int, step_deg: float) -> np.ndarray:
    yaw = np.radians(np.arange(n) * step_deg)
    R = G.so3_exp(np.stack([np.zeros(n), yaw, np.zeros(n)], 1))  # about the camera's y (down) axis
    return G.make_pose(R, np.zeros((n, 3)))


def random_drive(n: int, seed: int) -> np.ndarray:
    """A drive with stops, slow creeps and sharp turns, so every criterion fires somewhere."""
    rng = np.random.default_rng(seed)
    rel = []
    for _ in range(n - 1):
        speed = rng.choice([0.0, 0.1, 0.6, 1.2])
        turn = rng.choice([0.0, 0.5, 3.0]) * rng.choice([-1, 1])
        rel.append(G.make_pose(G.so3_exp(np.array([0.0, math.radians(turn), 0.0])), [0.0, 0.0, speed]))
    return G.trajectory_from_relative(np.stack(rel))


def random_embeddings(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = rng.normal(size=(n, 8)) * rng.choice([0.0, 0.05, 0.8], size=(n, 1))
    return np.cumsum(steps, 0).astype(np.float32)


def assert_selection_is_the_greedy_rule(poses, kf, conf):
    """Every keyframe passed a threshold since the previous one, and no frame in between did."""
    assert kf[0] == 0
    last = 0
    keyset = set(kf.tolist())
    for i in range(1, len(poses)):
        rel = G.relative_pose(poses[last], poses[i])
        moved = np.linalg.norm(poses[i, :3, 3] - poses[last, :3, 3]) >= conf.min_translation_m
        turned = math.degrees(G.rotation_angle(rel[:3, :3])) >= conf.min_rotation_deg
        assert (i in keyset) == (moved or turned), f"frame {i}"
        if i in keyset:
            last = i


def test_straight_drive_translation_threshold():
    kf = select_keyframes(straight(20, 0.5), None, KeyframeConfig(min_translation_m=1.5))
    assert kf.tolist() == [0, 3, 6, 9, 12, 15, 18]
    assert kf.dtype == np.int64


def test_rotation_only_trigger():
    poses = turning_on_the_spot(21, 1.0)
    kf = select_keyframes(poses, None, KeyframeConfig(min_translation_m=1.5, min_rotation_deg=5.0))
    # 1 degree a frame: every 5th frame (float round-off may land 5 degrees just under: allow the next)
    assert kf[0] == 0 and len(kf) in (4, 5)
    assert np.all(np.diff(kf) >= 5) and np.all(np.diff(kf) <= 6)
    # the same turn with a higher rotation threshold yields fewer keyframes; translation never fires
    assert len(select_keyframes(poses, None, KeyframeConfig(min_rotation_deg=9.5))) == 3


def test_standing_still_gives_only_the_first_frame():
    poses = straight(30, 0.0)
    assert select_keyframes(poses).tolist() == [0]
    assert select_keyframes(poses[:0]).tolist() == []


def test_embedding_trigger():
    poses = straight(10, 0.0)
    emb = np.zeros((10, 4), np.float32)
    emb[6:] = [1.0, 0.0, 0.0, 0.0]  # the view changed at frame 6 while the car stood still
    conf = KeyframeConfig(max_embedding_distance=0.5)
    assert select_keyframes(poses, emb, conf).tolist() == [0, 6]
    assert select_keyframes(poses, emb, KeyframeConfig()).tolist() == [0]  # criterion off
    assert select_keyframes(poses, None, conf).tolist() == [0]  # no embeddings given


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_selection_follows_the_greedy_rule_and_is_deterministic(seed):
    poses = random_drive(300, seed)
    conf = KeyframeConfig()
    kf = select_keyframes(poses, None, conf)
    assert_selection_is_the_greedy_rule(poses, kf, conf)
    np.testing.assert_array_equal(select_keyframes(poses.copy(), None, conf), kf)


def test_kitti00_keyframes_follow_the_rule():
    poses = read_kitti_poses(require_kitti00() / "KITTI_00_gt.txt")[:1500]
    conf = KeyframeConfig()
    kf = select_keyframes(poses, None, conf)
    assert_selection_is_the_greedy_rule(poses, kf, conf)
    length = G.path_lengths(poses)[-1]
    max_step = np.diff(G.path_lengths(poses)).max()
    # gaps are at least 1.5 m except on turns, and at most 1.5 m plus one frame's motion
    assert length / (1.5 + max_step) <= len(kf) <= length / 1.5 * 1.2


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 1000),
    cuts=st.lists(st.integers(0, 120), max_size=6),
    restart=st.booleans(),
    use_emb=st.booleans(),
)
def test_chunked_selection_equals_batch(seed, cuts, restart, use_emb):
    poses = random_drive(120, seed)
    emb = random_embeddings(120, seed) if use_emb else None
    conf = KeyframeConfig(min_translation_m=1.0, min_rotation_deg=4.0, max_embedding_distance=1.0)
    expected = select_keyframes(poses, emb, conf)

    bounds = [0, *sorted(cuts), 120]
    sel = KeyframeSelector(conf)
    got = []
    for a, b in itertools.pairwise(bounds):
        got.extend(sel.update(poses[a:b], None if emb is None else emb[a:b]).tolist())
        if restart:  # the service restarts between upload batches: state goes through JSON
            sel = KeyframeSelector.from_state(json.loads(json.dumps(sel.state())))
    assert got == expected.tolist()
    assert sel.frames_seen == 120 and sel.keyframes_selected == len(expected)


def test_state_round_trip_is_exact():
    poses = random_drive(50, 3)
    emb = random_embeddings(50, 3)
    sel = KeyframeSelector(KeyframeConfig(max_embedding_distance=0.7))
    sel.update(poses, emb)
    back = KeyframeSelector.from_state(json.loads(json.dumps(sel.state())))
    assert back.conf == sel.conf
    assert back.frames_seen == 50
    assert sel.last_pose is not None and back.last_pose is not None
    np.testing.assert_array_equal(back.last_pose, sel.last_pose)
    assert sel.last_embedding is not None and back.last_embedding is not None
    np.testing.assert_array_equal(back.last_embedding, sel.last_embedding)
    assert KeyframeSelector().state()["last_pose"] is None


def test_bad_inputs():
    with pytest.raises(ShapeError, match=r"expected poses \(N, 4, 4\), got \(3, 3, 4\)"):
        select_keyframes(np.zeros((3, 3, 4)))
    with pytest.raises(ShapeError, match=r"embeddings \(N=3, D\), got \(2, 4\)"):
        select_keyframes(straight(3, 1.0), np.zeros((2, 4)))
    with pytest.raises(ConfigError):
        KeyframeConfig(min_translation_m=0.0)
    with pytest.raises(ConfigError, match="not a KeyframeSelector state"):
        KeyframeSelector.from_state({"config": {}})
