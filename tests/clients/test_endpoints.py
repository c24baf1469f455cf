"""Every endpoint, through both clients, against the fake service."""

from __future__ import annotations

import json
from datetime import datetime

import httpx
import pytest

from clients import (
    AsyncMapClient,
    Camera,
    ConflictError,
    FrameMeta,
    GraphEdge,
    InputError,
    Map,
    MapClient,
    MapGraph,
    NotFoundError,
    ValidationError,
    pose_matrix,
)
from tests.clients.fake_service import ODOMETRY_SIGMAS, session_frame_pose, synthetic_pose, translation_z

CAMERA = Camera(fx=500.0, fy=510.0, cx=16.0, cy=12.0, width=32, height=24)


def _drive(client, make_pngs, n=7, name="drive", seed=0):
    m = client.create_map(name, description="a test map")
    session = client.create_session(m.id, vehicle_id="car-1", camera=CAMERA)
    paths = make_pngs(n, seed=seed)
    client.upload_sequence(session, paths, batch_size=5, progress=False)
    return m, session, paths


def test_health(make_client):
    health = make_client().health()
    assert (health.status, health.database, health.maps) == ("ok", "sqlite", 0)
    assert set(health.models) == {"vo", "mapper", "flow"}


def test_maps_create_list_get_delete(make_client, state):
    client = make_client()
    a = client.create_map("a", description="first")
    b = client.create_map("b")
    assert isinstance(a, Map) and a.description == "first" and a.session_count == 0
    assert a.encoder_version == "fake-1" and a.created_at.tzinfo is not None
    assert [m.name for m in client.list_maps()] == ["a", "b"]
    for name in "cdefg":
        client.create_map(name)
    state.hits.clear()
    assert [m.name for m in client.list_maps(page_size=2)] == list("abcdefg")
    assert state.hits["list_maps"] == 4
    state.hits.clear()
    assert len(client.list_maps(page_size=7)) == 7 and state.hits["list_maps"] == 1  # count ends it
    for name in "cdefg":
        client.delete_map(client.resolve_map(name).id)
    assert client.get_map(b.id) == b
    client.delete_map(a.id)
    assert [m.id for m in client.list_maps()] == [b.id]
    with pytest.raises(NotFoundError):
        client.get_map(a.id)


def test_sessions_and_counts(make_client, make_pngs):
    client = make_client()
    m, session, _ = _drive(client, make_pngs, n=7)
    assert session.camera == CAMERA and session.vehicle_id == "car-1"
    fresh = client.get_session(session.id)
    assert (fresh.frame_count, fresh.keyframe_count, fresh.next_index) == (7, 3, 7)
    assert client.get_map(m.id).frame_count == 7
    assert client.get_map(m.id).keyframe_count == 3


def test_create_answer_without_next_index_means_zero(make_client):
    client = make_client()
    m = client.create_map("m")
    assert client.create_session(m.id, vehicle_id="v", camera=CAMERA).next_index == 0


def test_upload_frames_returns_poses_and_keyframes(make_client, make_pngs):
    client = make_client()
    m = client.create_map("m")
    session = client.create_session(m.id, vehicle_id="v", camera=CAMERA)
    images = [p.read_bytes() for p in make_pngs(4)]  # bytes as well as paths
    result = client.upload_frames(session.id, images, [FrameMeta(i, float(i)) for i in range(4)])
    assert [f.index for f in result.frames] == [0, 1, 2, 3]
    assert result.keyframes_added == 2
    assert result.frames[2].pose == tuple(synthetic_pose(2))
    assert pose_matrix(result.frames[2].pose).shape == (3, 4)
    assert pose_matrix(result.frames[2].pose)[2, 3] == 2.0


def test_trajectory_formats(make_client, make_pngs):
    client = make_client()
    _, session, _ = _drive(client, make_pngs, n=4)
    frames = client.trajectory(session.id)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert frames[3].timestamp == pytest.approx(0.3) and frames[3].pose == tuple(synthetic_pose(3))
    kitti = client.trajectory(session.id, "kitti")
    assert len(kitti.splitlines()) == 4 and len(kitti.splitlines()[0].split()) == 12
    assert len(client.trajectory(session.id, "tum").splitlines()[0].split()) == 8
    with pytest.raises(InputError, match="trajectory format"):
        client.trajectory(session.id, "csv")


def test_keyframes_pages_and_iteration(make_client, state, make_pngs):
    client = make_client()
    m, session, _ = _drive(client, make_pngs, n=10)  # keyframes at 0, 3, 6, 9
    page = client.keyframes(m.id, offset=1, limit=2)
    assert [k.frame_index for k in page.data] == [3, 6] and page.count == 4
    assert page.data[0].session_id == session.id and page.data[0].pose == tuple(synthetic_pose(3))
    state.hits.clear()
    assert [k.frame_index for k in client.iter_keyframes(m.id, page_size=2)] == [0, 3, 6, 9]
    assert state.hits["keyframes"] == 2  # two full pages, and count says that is all
    assert [k.frame_index for k in client.iter_keyframes(m.id, page_size=3)] == [0, 3, 6, 9]


def test_keyframe_image(make_client, make_pngs):
    client = make_client()
    m, _, paths = _drive(client, make_pngs, n=4)
    kf = client.keyframes(m.id).data[1]
    assert client.keyframe_image(kf.id) == paths[kf.frame_index].read_bytes()
    with pytest.raises(NotFoundError):
        client.keyframe_image(10_000)


def test_relocalize(make_client, state, make_pngs):
    client = make_client()
    m, _, paths = _drive(client, make_pngs, n=10)
    result = client.relocalize(m.id, paths[4], k=3, method="tight")
    assert result.method == "tight" and len(result.candidates) == 3
    assert result.keyframe_id == result.candidates[0].keyframe_id
    assert result.pose == result.candidates[0].pose and not result.is_outlier
    assert state.last_reloc_camera is None
    assert client.relocalize(m.id, paths[4].read_bytes(), camera=CAMERA).method == "loose"
    assert state.last_reloc_camera == CAMERA.to_json()
    assert len(client.relocalize(m.id, paths[4]).candidates) == 4  # k defaults to 5; the map has 4
    with pytest.raises(InputError, match="method must be"):
        client.relocalize(m.id, paths[4], method="exact")


def test_export_to_bytes_and_import(make_client, make_pngs, tmp_path):
    client = make_client()
    m, _, _ = _drive(client, make_pngs, n=4, name="campus")
    data = client.export_map(m.id, "bundle")
    assert json.loads(data)["name"] == "campus"
    bundle = tmp_path / "campus.atdnmap"
    bundle.write_bytes(data)
    imported = client.import_map(bundle)
    assert imported.name == "campus (imported)" and imported.id != m.id
    assert client.import_map(data).name == "campus (imported) (imported)"
    assert client.import_map(data, name="copy").name == "copy"


def test_export_streams_to_a_file_or_a_folder(make_client, state, make_pngs, tmp_path):
    client = make_client()
    m, _, _ = _drive(client, make_pngs, n=4)
    state.export_padding_bytes = 1_000_000
    whole = client.export_map(m.id)
    path = client.export_map(m.id, dest=tmp_path / "out" / "x.bin")
    assert path == tmp_path / "out" / "x.bin" and path.read_bytes() == whole
    named = client.export_map(m.id, dest=tmp_path)
    assert named == tmp_path / f"map_{m.id}.atdn.zip" and named.read_bytes() == whole
    assert not list(tmp_path.rglob("*.part"))


def test_resolve_map(make_client):
    client = make_client()
    a = client.create_map("alpha")
    assert client.resolve_map(a.id) == a
    assert client.resolve_map(str(a.id)) == a
    assert client.resolve_map("alpha") == a
    with pytest.raises(InputError, match="no map named 'beta'"):
        client.resolve_map("beta")
    beta = client.resolve_map("beta", create=True)
    assert beta.name == "beta" and client.resolve_map("beta", create=True) == beta
    with pytest.raises(NotFoundError):
        client.resolve_map(999)
    numeric = client.create_map("2024")
    assert client.resolve_map("2024") == numeric  # no map with id 2024: the name is used


def test_extra_headers_and_ids_are_checked(make_client, state):
    client = make_client(headers={"X-Vehicle": "car-1"})
    client.health()
    assert state.last_headers["x-vehicle"] == "car-1"
    assert state.last_headers["user-agent"].startswith("atdn-client/")
    assert "authorization" not in state.last_headers
    with pytest.raises(InputError, match="map_id must be a non-negative integer"):
        client.get_map("7")
    with pytest.raises(InputError, match="base_url must be an http"):
        MapClient(base_url="localhost:8000")


# --------------------------------------------------------------------------- the shared map


def _second_vehicle(client, m, make_pngs, n=4, seed=50):
    """Another session in ``m``, of other places: it stays in its own frame (unaligned)."""
    session = client.create_session(m.id, vehicle_id="car-2", camera=CAMERA)
    paths = make_pngs(n, seed=seed)
    results = [client.upload_frames(session.id, [p], [FrameMeta(i, 0.1 * i)]) for i, p in enumerate(paths)]
    return session, paths, results


def test_shared_map_fields_are_parsed(make_client, state, make_pngs):
    client = make_client()
    m, a, a_paths = _drive(client, make_pngs, n=7)  # keyframes at 0, 3, 6
    b, b_paths, b_results = _second_vehicle(client, m, make_pngs)  # keyframes at 0, 3
    state.worker_lag_keyframes = 2
    got = client.get_map(m.id)
    assert (got.components, got.loop_edges, got.worker_lag_keyframes) == (2, 0, 2)
    assert (got.revision, got.optimised_at) == (0, None)
    assert client.get_session(a.id).aligned is True and client.get_session(b.id).aligned is False
    assert b.aligned is False  # the create answer too
    assert {r.aligned for r in b_results} == {False}
    assert client.upload_frames(a.id, [a_paths[0].read_bytes()], [FrameMeta(7, 0.7)]).aligned is True
    [kf] = [k for k in client.iter_keyframes(m.id) if k.session_id == b.id and k.frame_index == 3]
    assert kf.pose == tuple(synthetic_pose(3)) and kf.pose_session == tuple(session_frame_pose(3))
    found = client.relocalize(m.id, b_paths[3])
    assert (found.keyframe_id, found.session_id, found.aligned) == (kf.id, b.id, False)
    assert client.relocalize(m.id, a_paths[6]).session_id == a.id
    assert client.relocalize(m.id, a_paths[6]).aligned is True


def test_an_older_service_parses_with_defaults(make_client, state, make_pngs):
    state.legacy = True
    client = make_client()
    m, _, paths = _drive(client, make_pngs, n=4)
    assert "revision" not in state.map_out(state.maps[m.id])  # the fake really leaves them out
    got = client.get_map(m.id)
    assert (got.revision, got.components, got.loop_edges, got.worker_lag_keyframes) == (0, 0, 0, 0)
    assert got.optimised_at is None and got.keyframe_count == 2
    b, _, b_results = _second_vehicle(client, m, make_pngs, n=1)
    assert b.aligned is True and client.get_session(b.id).aligned is True  # one frame per map then
    assert b_results[0].aligned is None and b_results[0].keyframes_added == 1
    assert [k.pose_session for k in client.iter_keyframes(m.id)] == [None] * 3
    found = client.relocalize(m.id, paths[3])
    assert (found.session_id, found.aligned) == (None, None) and found.keyframe_id is not None


def test_graph_nodes_edges_and_components(make_client, state, make_pngs):
    client = make_client()
    m, a, _ = _drive(client, make_pngs, n=7)  # keyframes at 0, 3, 6
    b, _, _ = _second_vehicle(client, m, make_pngs)  # keyframes at 0, 3
    state.hits.clear()
    graph = client.graph(m.id)
    assert state.hits["graph"] == 1 and state.hits.total() == 1
    assert isinstance(graph, MapGraph) and (graph.map_id, graph.revision) == (m.id, 0)
    assert graph.components == ((a.id,), (b.id,))
    keyframes = list(client.iter_keyframes(m.id))
    assert [n.id for n in graph.nodes] == [k.id for k in keyframes]
    assert [(n.session_id, n.frame_index, n.pose) for n in graph.nodes] == [
        (k.session_id, k.frame_index, k.pose) for k in keyframes
    ]
    a0, a3, a6, b0, b3 = (k.id for k in keyframes)
    assert [(e.source, e.target) for e in graph.edges] == [(a0, a3), (a3, a6), (b0, b3)]
    first = graph.edges[0]
    assert isinstance(first, GraphEdge) and (first.kind, first.status) == ("odometry", "accepted")
    assert tuple(translation_z(3)) == first.T and pose_matrix(first.T)[2, 3] == 3.0
    assert first.sigmas == tuple(ODOMETRY_SIGMAS) and first.stats == {}
    with pytest.raises(NotFoundError):
        client.graph(m.id + 100)


def test_merge_joins_the_source_and_removes_it(make_client, state, make_pngs):
    client = make_client()
    one, a, _ = _drive(client, make_pngs, n=7, name="one")  # keyframes of images 0, 3, 6
    two, b, _ = _drive(client, make_pngs, n=4, name="two")  # keyframes of images 0, 3: they overlap
    moved = [k.id for k in client.iter_keyframes(two.id)]
    merged = client.merge_maps(one.id, source_map_id=two.id)
    assert [json.loads(body) for body in state.merge_bodies] == [{"source_map_id": two.id}]
    assert state.last_headers["content-type"] == "application/json"
    assert isinstance(merged, Map) and (merged.id, merged.name) == (one.id, "one")
    assert (merged.session_count, merged.keyframe_count, merged.components, merged.loop_edges) == (2, 5, 1, 2)
    assert merged.revision == 1 and isinstance(merged.optimised_at, datetime)
    assert merged.optimised_at.tzinfo is not None
    assert client.get_map(one.id) == merged
    with pytest.raises(NotFoundError):
        client.get_map(two.id)
    assert client.get_session(b.id).map_id == one.id and client.get_session(b.id).aligned is True
    graph = client.graph(one.id)
    assert graph.components == ((a.id, b.id),) and graph.revision == 1
    inter = [e for e in graph.edges if e.kind == "inter_session"]
    assert {e.target for e in inter} == set(moved)  # keyframe ids survive the move
    assert inter[0].stats == {"inliers": 120.0, "merge": 1.0}


def test_merge_refusals(make_client, state, make_pngs):
    client = make_client()
    one, _, _ = _drive(client, make_pngs, n=7, name="one")
    far, _, _ = _drive(client, make_pngs, n=4, name="far", seed=50)  # other places
    with pytest.raises(ConflictError) as info:
        client.merge_maps(one.id, source_map_id=far.id)
    exc = info.value
    assert exc.detail == f"no verified overlap between map {far.id} and map {one.id}: nothing was merged"
    assert exc.code == "no_overlap" and exc.status_code == 409
    assert f"POST /v1/maps/{one.id}/merge -> 409" in str(exc)
    assert client.get_map(far.id).keyframe_count == 2 and client.get_map(one.id).session_count == 1
    with pytest.raises(ValidationError, match="cannot be merged into itself"):
        client.merge_maps(one.id, source_map_id=one.id)
    with pytest.raises(NotFoundError, match=f"map {far.id + 100} not found"):
        client.merge_maps(one.id, source_map_id=far.id + 100)
    assert state.hits["merge"] == 3
    with pytest.raises(InputError, match="source_map_id must be a non-negative integer"):
        client.merge_maps(one.id, source_map_id=-1)
    with pytest.raises(InputError, match="target_map_id must be a non-negative integer"):
        client.merge_maps("1", source_map_id=far.id)
    assert state.hits["merge"] == 3  # refused before anything was sent


MAP_JSON = {
    "id": 3,
    "name": "one",
    "description": "",
    "created_at": "2024-05-01T10:00:00+00:00",
    "session_count": 2,
    "frame_count": 20,
    "keyframe_count": 8,
    "encoder_version": "e1",
    "revision": 4,
    "optimised_at": "2024-05-01T10:05:00+00:00",
    "components": 1,
    "loop_edges": 6,
    "worker_lag_keyframes": 0,
}
GRAPH_JSON = {"map_id": 3, "revision": 4, "components": [[1, 2]], "nodes": [], "edges": []}


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_graph_and_merge_request_shapes(kind, portal):
    """The exact requests, seen by a mock transport: method, path and body."""
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=GRAPH_JSON if request.url.path.endswith("/graph") else MAP_JSON)

    transport = httpx.MockTransport(handler)
    if kind == "sync":
        with MapClient(base_url="http://mock/prefix", transport=transport, retries=0) as client:
            graph, merged = client.graph(3), client.merge_maps(3, source_map_id=5)
    else:

        async def run():
            async with AsyncMapClient(base_url="http://mock/prefix", transport=transport, retries=0) as client:
                return await client.graph(3), await client.merge_maps(3, source_map_id=5)

        graph, merged = portal.call(run)
    get, post = seen
    assert (get.method, get.url.path, get.content) == ("GET", "/prefix/v1/maps/3/graph", b"")
    assert (post.method, post.url.path) == ("POST", "/prefix/v1/maps/3/merge")
    assert json.loads(post.content) == {"source_map_id": 5} and post.headers["content-type"] == "application/json"
    assert graph == MapGraph(map_id=3, revision=4, components=((1, 2),), nodes=(), edges=())
    assert (merged.revision, merged.components, merged.loop_edges) == (4, 1, 6)
    assert merged.optimised_at == datetime.fromisoformat("2024-05-01T10:05:00+00:00")
