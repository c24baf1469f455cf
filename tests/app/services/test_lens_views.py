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
