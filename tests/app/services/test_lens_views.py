import numpy as np

from app.services.lens_views import LensView, ViewIndex, lens_views_for, view_key
from models.data.kitti import Intrinsics
from models.data.synth.conditions import CameraRig
from models.reloc import KeyframeSet
from models.views import CANONICAL_CAMERA, same_camera

KITTI = CANONICAL_CAMERA.scaled(1241, 376)  # as a client sends it, at its own size


def lens(fov_deg: float) -> Intrinsics:
    return CameraRig(fov_deg=fov_deg).intrinsics(KITTI)


def test_a_query_and_a_map_of_the_encoders_camera_ask_for_no_view() -> None:
    assert lens_views_for(KITTI, [KITTI, lens(95)]) == []
    assert lens_views_for(lens(115), [KITTI]) == []


def test_a_narrow_lens_on_either_side_asks_for_the_view_both_see() -> None:
    tele = lens(60).scaled(416, 128)
    # the query's own lens
    (view,) = lens_views_for(lens(60), [KITTI])
    assert same_camera(view, tele)
    # a session's lens: a car's query in a map a van drove, and a wide query there too
    for query in (KITTI, lens(95)):
        (view,) = lens_views_for(query, [KITTI, lens(60), lens(60)])
        assert same_camera(view, tele)
    # two narrow lenses: each view once, the narrower inside the other
    views = lens_views_for(KITTI, [lens(70), lens(60)])
    assert len(views) == 2 and sorted(v.fx for v in views)[1] > sorted(v.fx for v in views)[0]


def test_a_view_answers_only_the_keyframes_of_the_querys_snapshot() -> None:
    view = LensView(key=view_key(1, "enc", CANONICAL_CAMERA), camera=CANONICAL_CAMERA)
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(5, 8)).astype(np.float32)
    view.add(np.array([10, 11, 12, 13, 14]), emb)
    view.add(np.array([12, 15]), rng.normal(size=(2, 8)).astype(np.float32))  # 12 is held already
    assert view.ids.tolist() == [10, 11, 12, 13, 14, 15]
    np.testing.assert_array_equal(view.embeddings[2], emb[2])
    assert view.missing(np.array([9, 10, 16])).tolist() == [9, 16]
    known = KeyframeSet(poses=np.tile(np.eye(4), (3, 1, 1)), ids=np.array([10, 12, 14]))
    assert view.embeddings is not None
    index = ViewIndex.of(view.ids, view.embeddings, known, distribution_rows=2)
    assert len(index) == 3
    d, ids = index.search(emb[[2]], 3)
    assert ids[0, 0] == 12 and set(ids[0].tolist()) == {10, 12, 14} and d[0, 0] < 1e-5
    d_all, ids_all = index.distances_to_all(emb[0])
    assert d_all.shape == (2,)
    assert len(ids_all) == 2 and set(ids_all.tolist()) <= {10, 12, 14}  # an even stride of two


def test_a_catch_up_appends_in_place_and_leaves_an_index_taken_before_it_as_it_was() -> None:
    view = LensView(key=view_key(1, "enc", CANONICAL_CAMERA), camera=CANONICAL_CAMERA)
    rng = np.random.default_rng(1)
    emb = rng.normal(size=(200, 8)).astype(np.float32)
    view.add(np.arange(100, 110), emb[:10])
    before_ids, before_emb = view.ids, view.embeddings
    assert before_emb is not None
    known = KeyframeSet(poses=np.tile(np.eye(4), (10, 1, 1)), ids=np.arange(100, 110))
    taken = ViewIndex.of(before_ids, before_emb, known, distribution_rows=16, sq_norms=view.sq_norms)
    view.add(np.arange(110, 120), emb[10:20])  # newer keyframes: written into the room after the rows
    assert view.ids is not before_ids and view.ids.tolist() == list(range(100, 120))
    assert view.embeddings is not None and np.shares_memory(view.embeddings, before_emb)
    assert before_ids.tolist() == list(range(100, 110)) and len(taken) == 10
    _, found = taken.search(emb[[15]], 10)
    assert set(found[0].tolist()) == set(range(100, 110))  # the index taken before sees its own rows only
    view.add(np.arange(120, 200), emb[20:100])  # past the room: copied once into a larger buffer
    view.add(np.array([5, 150]), emb[100:102])  # an older id (out of order), and one held already
    assert view.ids.tolist() == [5, *range(100, 200)]
    np.testing.assert_array_equal(view.embeddings[0], emb[100])
    np.testing.assert_array_equal(view.embeddings[1:], emb[:100])
    np.testing.assert_allclose(view.sq_norms, (view.embeddings.astype(np.float64) ** 2).sum(1), rtol=1e-12)


def test_a_view_whose_keyframes_the_snapshot_all_holds_answers_as_the_copied_one_does() -> None:
    view = LensView(key=view_key(1, "enc", CANONICAL_CAMERA), camera=CANONICAL_CAMERA)
    rng = np.random.default_rng(2)
    view.add(np.arange(1, 41), rng.normal(size=(40, 16)).astype(np.float32))
    assert view.embeddings is not None
    queries = rng.normal(size=(3, 16)).astype(np.float32)
    every = KeyframeSet(poses=np.tile(np.eye(4), (40, 1, 1)), ids=np.arange(1, 41))
    fast = ViewIndex.of(view.ids, view.embeddings, every, distribution_rows=8, sq_norms=view.sq_norms)
    slow = ViewIndex.of(view.ids.copy(), view.embeddings.copy(), every, distribution_rows=8)
    for a, b in zip(fast.search(queries, 5), slow.search(queries, 5), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    for a, b in zip(fast.distances_to_all(queries[0]), slow.distances_to_all(queries[0]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    some = KeyframeSet(poses=np.tile(np.eye(4), (20, 1, 1)), ids=np.arange(1, 41, 2))
    part = ViewIndex.of(view.ids, view.embeddings, some, distribution_rows=8, sq_norms=view.sq_norms)
    _, ids = part.search(queries, 20)
    assert set(ids.ravel().tolist()) == set(range(1, 41, 2))
