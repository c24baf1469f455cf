"""Every endpoint, through both clients, against the fake service."""

from __future__ import annotations

import json

import pytest

from clients import AuthError, Camera, FrameMeta, InputError, Map, MapClient, NotFoundError, pose_matrix
from tests.clients.fake_service import synthetic_pose

CAMERA = Camera(fx=500.0, fy=510.0, cx=16.0, cy=12.0, width=32, height=24)


def _drive(client, make_pngs, n=7, name="drive"):
    m = client.create_map(name, description="a test map")
    session = client.create_session(m.id, vehicle_id="car-1", camera=CAMERA)
    paths = make_pngs(n)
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


def test_api_key_is_sent_as_bearer(make_client, state):
    state.api_key = "s3cret"
    with pytest.raises(AuthError) as info:
        make_client().health()
    assert info.value.status_code == 401 and info.value.code == "unauthenticated"
    assert make_client(api_key="s3cret").health().status == "ok"
    assert state.auth_headers[-1] == "Bearer s3cret"
    assert "s3cret" not in repr(make_client(api_key="s3cret"))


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
