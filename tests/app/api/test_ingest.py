import json

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.db import repositories as repo
from app.db.engine import begin_write
from app.db.models import Frame, IdempotencyRecord, Keyframe
from models import geometry as G
from models.data.kitti import read_kitti_poses
from models.keyframes import select_keyframes
from tests.utils.drives import tiny_drive
from tests.utils.service import Drive, frames_form


def upload(client: TestClient, session_id: int, drive: Drive, start: int, stop: int, key: str | None = None):
    files, data = frames_form(drive, start, stop)
    headers = {"Idempotency-Key": key} if key else {}
    return client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data, headers=headers)


def poses_of(body: dict) -> np.ndarray:
    return G.to_homogeneous(np.array([f["pose"] for f in body["frames"]]))


def test_ingest_gives_poses_and_keyframes(client: TestClient, session_id: int, drive: Drive) -> None:
    r = upload(client, session_id, drive, 0, 32)
    assert r.status_code == 200, r.text
    body = r.json()
    assert [f["index"] for f in body["frames"]] == list(range(32))
    poses = poses_of(body)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    kf = [f["keyframe_id"] for f in body["frames"] if f["keyframe_id"] is not None]
    assert body["keyframes_added"] == len(kf) >= 2
    assert body["frames"][0]["keyframe_id"] is not None  # a session's first frame is a keyframe
    # the VO moved the car about as far as it really drove (the bundled weights' accuracy is
    # measured in BENCHMARKS.md; this only catches a broken chain or a lost scale)
    gt = G.relative_pose(drive.poses[0], drive.poses[31])[:3, 3]
    est = poses[31][:3, 3]
    assert np.linalg.norm(est) == pytest.approx(np.linalg.norm(gt), rel=0.3)
    assert est @ gt / (np.linalg.norm(est) * np.linalg.norm(gt)) > 0.9
    s = client.get(f"/v1/sessions/{session_id}").json()
    assert (s["frame_count"], s["keyframe_count"], s["next_index"]) == (32, len(kf), 32)


def test_vo_continues_across_batches(client: TestClient, make_client, drive: Drive, session_id: int) -> None:
    """Three batches, and a service restart between two of them, continue one drive: its tail
    frame, its pose and its speed track (geometric VO's smoothed scale) all carry over."""
    whole = poses_of(upload(client, session_id, drive, 0, 32).json())
    m = client.post("/v1/maps", json={"name": "batched"}).json()
    sid = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "car-2", "camera": drive.camera}).json()["id"]
    bounds = [(0, 1), (1, 21), (21, 32)]  # a first batch of one frame: a track with a time and no step
    parts = [upload(client, sid, drive, *bounds[0]).json(), upload(client, sid, drive, *bounds[1]).json()]
    restarted = make_client()
    parts.append(upload(restarted, sid, drive, *bounds[2]).json())
    batched = np.concatenate([poses_of(p) for p in parts])
    # the same drive through the service's VO in memory, with the same batches
    np.testing.assert_allclose(batched, drive_in_memory(client, drive, bounds), atol=1e-5)
    # one batch sees further ahead at the cuts; the drives still agree to a few per cent
    moved = np.linalg.norm(whole[-1, :3, 3])
    assert np.linalg.norm(batched[-1, :3, 3] - whole[-1, :3, 3]) < 0.05 * moved
    np.testing.assert_allclose(batched[:, :3, :3], whole[:, :3, :3], atol=1e-5)  # the scale alone differs
    # keyframe selection continues across the batches and the restart too: as over the whole drive
    conf = client.app.state.services.pipeline.keyframe_config  # type: ignore[attr-defined]
    assert conf.max_embedding_distance is None  # (else the embeddings would take part)
    expected = select_keyframes(batched, conf=conf).tolist()
    assert [k["frame_index"] for k in all_keyframes(client, sid)] == expected


def drive_in_memory(client: TestClient, drive: Drive, bounds: list[tuple[int, int]]) -> np.ndarray:
    """Session-frame poses of the drive's frames, batch by batch through the service's VO, the
    speed track carried in memory."""
    from app.services.images import decode_image
    from app.services.pipeline import resize_for_network
    from models.data.kitti import Intrinsics

    pipeline = client.app.state.services.pipeline  # type: ignore[attr-defined]
    rgb = [decode_image(p, name="frame", max_pixels=10**7) for p in drive.pngs]
    images = resize_for_network(rgb, pipeline.image_size)
    intr = Intrinsics(**drive.camera).scaled(*pipeline.image_size)
    poses, track = [np.eye(4)], None
    for start, stop in bounds:
        a = max(start - 1, 0)
        pairs = (images[a : stop - 1], images[a + 1 : stop])
        rel, track = pipeline.vo.estimate_drive(*pairs, intr, drive.times[a:stop], track)
        for T in rel:
            poses.append(poses[-1] @ T)
    return np.stack(poses)


def all_keyframes(client: TestClient, session_id: int) -> list[dict]:
    map_id = client.get(f"/v1/sessions/{session_id}").json()["map_id"]
    data = client.get(f"/v1/maps/{map_id}/keyframes", params={"limit": 1000}).json()["data"]
    return [k for k in data if k["session_id"] == session_id]


def test_indices_must_continue_the_session(client: TestClient, session_id: int, drive: Drive) -> None:
    assert upload(client, session_id, drive, 0, 8).status_code == 200
    again = upload(client, session_id, drive, 0, 8)
    assert again.status_code == 409
    assert again.json()["detail"] == f"session {session_id} expects frame index 8 next, got 0"
    gap = upload(client, session_id, drive, 10, 12)
    assert gap.status_code == 409
    assert client.get(f"/v1/sessions/{session_id}").json()["frame_count"] == 8


def _count(client: TestClient, model) -> int:
    services = client.app.state.services  # type: ignore[attr-defined]
    with services.sessions() as db:
        return int(db.scalar(select(func.count(model.id))) or 0)


@pytest.mark.parametrize(
    ("mutate", "status", "detail"),
    [
        (lambda f, d: (f, {"meta": "{not json"}), 422, "meta is not valid"),
        (lambda f, d: (f, {"meta": json.dumps({"frames": []})}), 422, "meta is not valid"),
        (lambda f, d: (f[:-1], d), 422, "meta lists 4 frames but 3 images were sent"),
        (lambda f, d: ([*f[:2], ("images", ("x.png", b"not an image", "image/png")), f[3]], d), 422, "image 2 (x.png)"),
        (
            lambda f, d: (f, {"meta": json.dumps({"frames": [{"index": i, "timestamp": 0.0} for i in (0, 1, 3, 4)]})}),
            422,
            "consecutive",
        ),
    ],
)
def test_bad_batches_store_nothing(client: TestClient, session_id: int, drive: Drive, mutate, status, detail) -> None:
    files, data = mutate(*frames_form(drive, 0, 4))
    r = client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data)
    assert r.status_code == status, r.text
    assert detail in r.json()["detail"]
    assert _count(client, Frame) == 0
    assert _count(client, Keyframe) == 0
    assert client.get(f"/v1/sessions/{session_id}").json()["next_index"] == 0


def test_corrupt_and_mis_sized_images(client: TestClient, session_id: int, drive: Drive) -> None:
    files, data = frames_form(drive, 0, 2)
    truncated = drive.pngs[1][: len(drive.pngs[1]) // 2]
    r = client.post(
        f"/v1/sessions/{session_id}/frames", files=[files[0], ("images", ("t.png", truncated, "image/png"))], data=data
    )
    assert r.status_code == 422
    assert "image 1 (t.png)" in r.json()["detail"]
    small = cv2.imencode(".png", np.zeros((64, 208, 3), np.uint8))[1].tobytes()
    r = client.post(
        f"/v1/sessions/{session_id}/frames", files=[files[0], ("images", ("s.png", small, "image/png"))], data=data
    )
    assert r.status_code == 422
    assert "208x64 but the session's camera is 416x128" in r.json()["detail"]
    assert _count(client, Frame) == 0


def test_decompression_bomb_is_refused_before_decoding(client: TestClient, session_id: int, drive: Drive) -> None:
    # a 20000 x 20000 PNG of zeros compresses to a few hundred KB but would need 1.2 GB decoded
    bomb = cv2.imencode(".png", np.zeros((20000, 20000), np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()
    _, data = frames_form(drive, 0, 1)
    r = client.post(f"/v1/sessions/{session_id}/frames", files=[("images", ("b.png", bomb, "image/png"))], data=data)
    assert r.status_code == 413
    assert "20000x20000" in r.json()["detail"]


def test_limits(make_client, drive: Drive) -> None:
    client = make_client(max_batch_frames=4, max_upload_mb=1)
    m = client.post("/v1/maps", json={"name": "lim"}).json()
    sid = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": drive.camera}).json()["id"]
    r = upload(client, sid, drive, 0, 5)
    assert r.status_code == 413
    assert "at most 4" in r.json()["detail"]
    big = [("images", ("big.png", b"\x89PNG\r\n\x1a\n" + b"0" * (1 << 20), "image/png"))]
    r = client.post(f"/v1/sessions/{sid}/frames", files=big, data=frames_form(drive, 0, 1)[1])
    assert r.status_code == 413
    assert r.json()["code"] == "payload_too_large"


def test_unknown_session(client: TestClient, drive: Drive) -> None:
    r = upload(client, 424242, drive, 0, 2)
    assert r.status_code == 404
    assert r.json()["detail"] == "session 424242 does not exist"


# ------------------------------------------------------------------ idempotency


def test_idempotent_replay_returns_the_stored_response(client: TestClient, session_id: int, drive: Drive) -> None:
    first = upload(client, session_id, drive, 0, 6, key="batch-0")
    assert first.status_code == 200
    replay = upload(client, session_id, drive, 0, 6, key="batch-0")
    assert replay.status_code == 200
    assert replay.json() == first.json()
    assert _count(client, Frame) == 6
    assert client.get(f"/v1/sessions/{session_id}").json()["next_index"] == 6


def test_same_key_other_payload_is_422(client: TestClient, session_id: int, drive: Drive) -> None:
    assert upload(client, session_id, drive, 0, 4, key="k").status_code == 200
    r = upload(client, session_id, drive, 4, 8, key="k")
    assert r.status_code == 422
    assert r.json()["code"] == "idempotency_mismatch"
    assert _count(client, Frame) == 4


def test_same_key_in_flight_is_409(client: TestClient, session_id: int, drive: Drive) -> None:
    from app.services.ingest import Upload, parse_meta, request_fingerprint

    files, data = frames_form(drive, 0, 3)
    uploads = [Upload(filename=f[1][0], data=f[1][1]) for f in files]
    services = client.app.state.services  # type: ignore[attr-defined]
    with services.sessions() as db:
        begin_write(db)
        repo.idempotency_begin(
            db,
            scope=f"session:{session_id}:frames",
            key="busy",
            request_hash=request_fingerprint(parse_meta(data["meta"]), uploads),
        )
        db.commit()
    r = client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data, headers={"Idempotency-Key": "busy"})
    assert r.status_code == 409
    assert r.json()["code"] == "idempotency_in_flight"


def test_a_failed_request_releases_its_key(client: TestClient, session_id: int, drive: Drive) -> None:
    files, data = frames_form(drive, 0, 2)
    bad = [files[0], ("images", ("bad.png", b"junk", "image/png"))]
    r = client.post(f"/v1/sessions/{session_id}/frames", files=bad, data=data, headers={"Idempotency-Key": "retry-me"})
    assert r.status_code == 422
    assert _count(client, IdempotencyRecord) == 0
    assert upload(client, session_id, drive, 0, 2, key="retry-me").status_code == 200


# ------------------------------------------------------------------ reading back


def test_trajectory_formats(client: TestClient, session_id: int, drive: Drive, tmp_path) -> None:
    body = upload(client, session_id, drive, 0, 12).json()
    kitti = client.get(f"/v1/sessions/{session_id}/trajectory", params={"format": "kitti"})
    assert kitti.status_code == 200
    path = tmp_path / "t.txt"
    path.write_text(kitti.text)
    np.testing.assert_allclose(read_kitti_poses(path), poses_of(body), atol=1e-8)
    tum = client.get(f"/v1/sessions/{session_id}/trajectory", params={"format": "tum"}).text.splitlines()
    assert len(tum) == 12
    assert all(len(line.split()) == 8 for line in tum)
    assert float(tum[3].split()[0]) == pytest.approx(drive.times[3], abs=1e-6)
    js = client.get(f"/v1/sessions/{session_id}/trajectory").json()
    assert [f["index"] for f in js["frames"]] == list(range(12))
    assert client.get(f"/v1/sessions/{session_id}/trajectory", params={"format": "xml"}).status_code == 422


def test_keyframes_listing_and_images(client: TestClient, session_id: int, drive: Drive) -> None:
    body = upload(client, session_id, drive, 0, 20).json()
    map_id = client.get(f"/v1/sessions/{session_id}").json()["map_id"]
    page = client.get(f"/v1/maps/{map_id}/keyframes", params={"limit": 2}).json()
    assert page["count"] == body["keyframes_added"]
    assert len(page["data"]) == 2
    rest = client.get(f"/v1/maps/{map_id}/keyframes", params={"offset": 2, "limit": 100}).json()["data"]
    ids = [k["id"] for k in page["data"] + rest]
    assert ids == sorted(ids)
    assert ids == [f["keyframe_id"] for f in body["frames"] if f["keyframe_id"] is not None]
    img = client.get(f"/v1/keyframes/{ids[1]}/image")
    assert img.status_code == 200
    assert img.headers["content-type"] == "image/jpeg"
    decoded = cv2.imdecode(np.frombuffer(img.content, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (128, 416, 3)
    assert client.get("/v1/keyframes/99999999/image").status_code == 404


def test_the_sessions_mount_height_sets_the_geometric_scale(client: TestClient, drive: Drive) -> None:
    """The drive's camera is 1.65 m above the road; told 1.2x that, geometric VO drives 1.2x as far."""
    assert client.app.state.services.settings.vo_mode == "geometric"  # type: ignore[attr-defined]
    m = client.post("/v1/maps", json={"name": "mounts"}).json()
    lengths = []
    for height in (1.65, 1.98):
        camera = {**drive.camera, "mount_height_m": height}
        r = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": f"car-{height}", "camera": camera})
        assert r.status_code == 201
        assert r.json()["camera"]["mount_height_m"] == height
        poses = poses_of(upload(client, r.json()["id"], drive, 0, 16).json())
        lengths.append(float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()))
    assert lengths[1] / lengths[0] == pytest.approx(1.2, abs=0.06)
    for bad in (0, -1.0, 11.0, "high"):
        camera = {**drive.camera, "mount_height_m": bad}
        r = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": camera})
        assert r.status_code == 422, bad
        assert "mount_height_m" in json.dumps(r.json()["detail"])


def test_a_cameras_mount_is_kept_and_its_frames_are_turned_back_for_the_encoder(
    client: TestClient, drive: Drive
) -> None:
    """A vehicle whose camera looks 4 degrees right and 3 down declares it; the encoder sees its
    frames as a camera looking straight ahead would (the same embedding as ``embed_images`` with
    that mount), where the same frames from an undeclared camera embed as they are."""
    from app.services.images import decode_image
    from models.data.kitti import Intrinsics
    from models.mapper import embed_images
    from models.views import mount_rotation

    services = client.app.state.services  # type: ignore[attr-defined]
    m = client.post("/v1/maps", json={"name": "turned"}).json()
    turned_camera = {**drive.camera, "mount_yaw_deg": 4.0, "mount_pitch_deg": -3.0}
    made = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "turned", "camera": turned_camera})
    assert made.status_code == 201, made.text
    assert made.json()["camera"]["mount_yaw_deg"] == 4.0 and made.json()["camera"]["mount_pitch_deg"] == -3.0
    plain = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "plain", "camera": drive.camera}).json()
    assert plain["camera"]["mount_yaw_deg"] is None
    embeddings = {}
    for sid in (made.json()["id"], plain["id"]):
        assert upload(client, sid, drive, 0, 8).status_code == 200
        with services.sessions() as db:
            rows = db.scalars(select(Keyframe).where(Keyframe.session_id == sid).order_by(Keyframe.id)).all()
            embeddings[sid] = (
                np.stack([np.frombuffer(r.embedding, np.float32) for r in rows]),
                [r.frame_index for r in rows],
            )
    frames = np.stack([decode_image(drive.pngs[i], name=f"frame {i}", max_pixels=1 << 20) for i in range(8)])
    encoder = services.pipeline.encoders.get(m["encoder_version"])
    camera = Intrinsics(**drive.camera)
    got, index = embeddings[made.json()["id"]]
    want = embed_images(encoder, frames[index], camera=camera, mount=mount_rotation(4.0, -3.0))
    np.testing.assert_allclose(got, want, atol=1e-4)
    as_taken, index_plain = embeddings[plain["id"]]
    np.testing.assert_allclose(as_taken, embed_images(encoder, frames[index_plain], camera=camera), atol=1e-4)
    assert np.abs(got[0] - as_taken[index_plain.index(index[0])]).max() > 1e-2
    for bad in (31.0, -45.0, "left"):
        for name in ("mount_yaw_deg", "mount_pitch_deg"):
            r = client.post(
                f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": {**drive.camera, name: bad}}
            )
            assert r.status_code == 422, (name, bad)
            assert name in json.dumps(r.json()["detail"])


def test_a_query_is_turned_back_as_its_camera_is_or_as_the_nearest_keyframes_camera_was(
    client: TestClient, drive: Drive, tmp_path
) -> None:
    """In a map of a turned camera, a keyframe's own frame finds itself when the query is turned
    back as the keyframe was: by the mount its camera declares, or, sent with no camera or with
    one that declares no turn, by that of the nearest keyframe's session; declared straight
    ahead, it is another picture. The
    map's bundle keeps the turn, and a vehicle offline answers as the service does."""
    from models.bundle import OfflineMap, unpack_bundle
    from models.data.kitti import Intrinsics

    m = client.post("/v1/maps", json={"name": "turned only"}).json()
    turned_camera = {**drive.camera, "mount_yaw_deg": 4.0, "mount_pitch_deg": -3.0}
    sid = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "turned", "camera": turned_camera}).json()[
        "id"
    ]
    body = upload(client, sid, drive, 0, 16).json()
    kf = next(f for f in body["frames"][3:] if f["keyframe_id"] is not None)

    def ask(camera: dict | None) -> dict:
        data = {} if camera is None else {"camera": json.dumps(camera)}
        files = {"image": ("q.png", drive.pngs[kf["index"]], "image/png")}
        r = client.post(f"/v1/maps/{m['id']}/relocalize", files=files, data=data)
        assert r.status_code == 200, r.text
        return r.json()

    # no camera, or one that declares no turn: the nearest keyframe's session's turn
    for camera in (None, turned_camera, drive.camera):
        found = ask(camera)
        assert found["keyframe_id"] == kf["keyframe_id"] and found["distance"] < 1e-2, camera
    straight = ask({**drive.camera, "mount_yaw_deg": 0.0})
    assert straight["distance"] > 0.05
    files = {"image": ("q.png", drive.pngs[0], "image/png")}
    r = client.post(
        f"/v1/maps/{m['id']}/relocalize",
        files=files,
        data={"camera": json.dumps({**drive.camera, "mount_yaw_deg": 60})},
    )
    assert r.status_code == 422 and "mount_yaw_deg" in r.text

    bundle = client.get(f"/v1/maps/{m['id']}/export", params={"format": "bundle"})
    (tmp_path / "m.zip").write_bytes(bundle.content)
    offline = OfflineMap.load(unpack_bundle(tmp_path / "m.zip", tmp_path / "m"))
    rgb = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(drive.pngs[kf["index"]], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )
    off = offline.relocalize(rgb)
    assert off.keyframe_id == kf["keyframe_id"] and off.distance < 1e-2
    assert offline.relocalize(rgb, camera=Intrinsics(**drive.camera)).distance < 1e-2
    assert offline.relocalize(rgb, camera=Intrinsics(**drive.camera), mount=np.eye(3)).distance > 0.05


@pytest.fixture(scope="module")
def turned_drive(tmp_path_factory: pytest.TempPathFactory) -> Drive:
    """48 frames of a procedural street from a camera turned 4 degrees right and 3 down on its car."""
    from models.data.synth.generate import generate_sequence

    root = tmp_path_factory.mktemp("turned")
    generate_sequence(
        root,
        "00",
        frames=48,
        width=416,
        height=128,
        seed=7,
        photometric=True,
        camera_yaw_deg=4.0,
        camera_pitch_deg=-3.0,
        workers=1,
        progress=False,
    )
    return Drive.open(root, "00")


def test_a_turn_declared_by_no_one_is_estimated_from_the_drive(make_client, turned_drive: Drive) -> None:
    """A session that declares no turn has it read from its VO once enough frame pairs tell it:
    from that batch on its keyframes embed turned back by the estimate, those before as taken.
    A declared turn is kept as declared, and with the estimate switched off nothing is read."""
    from app.services.images import decode_image
    from models.data.kitti import Intrinsics
    from models.mapper import embed_images
    from models.views import mount_rotation

    client = make_client(mount_estimate_pairs=20)
    services = client.app.state.services  # type: ignore[attr-defined]
    m = client.post("/v1/maps", json={"name": "estimated"}).json()
    sid = client.post(
        f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "undeclared", "camera": turned_drive.camera}
    ).json()["id"]
    assert upload(client, sid, turned_drive, 0, 16).status_code == 200
    s = client.get(f"/v1/sessions/{sid}").json()
    assert s["mount_source"] is None and s["camera"]["mount_yaw_deg"] is None  # 15 pairs: not yet
    assert upload(client, sid, turned_drive, 16, 32).status_code == 200
    s = client.get(f"/v1/sessions/{sid}").json()
    assert s["mount_source"] == "estimated" and s["mount_since_index"] == 16
    assert 20 <= s["mount_pairs"] <= 31
    yaw, pitch = s["camera"]["mount_yaw_deg"], s["camera"]["mount_pitch_deg"]
    assert yaw == pytest.approx(4.0, abs=0.75) and pitch == pytest.approx(-3.0, abs=0.75)
    assert upload(client, sid, turned_drive, 32, 48).status_code == 200
    after = client.get(f"/v1/sessions/{sid}").json()
    assert (after["camera"]["mount_yaw_deg"], after["mount_since_index"]) == (yaw, 16)  # made once

    with services.sessions() as db:
        rows = db.scalars(select(Keyframe).where(Keyframe.session_id == sid).order_by(Keyframe.id)).all()
        got = {r.frame_index: np.frombuffer(r.embedding, np.float32) for r in rows}
    frames = np.stack([decode_image(p, name="frame", max_pixels=1 << 20) for p in turned_drive.pngs])
    encoder = services.pipeline.encoders.get(m["encoder_version"])
    camera = Intrinsics(**turned_drive.camera)
    early = [i for i in got if i < 16]
    late = [i for i in got if i >= 16]
    assert early and late
    np.testing.assert_allclose(
        np.stack([got[i] for i in early]), embed_images(encoder, frames[early], camera=camera), atol=1e-4
    )
    turned_back = embed_images(encoder, frames[late], camera=camera, mount=mount_rotation(yaw, pitch))
    np.testing.assert_allclose(np.stack([got[i] for i in late]), turned_back, atol=1e-4)

    # a query with no camera is turned back as the nearest keyframe's session was
    index = late[len(late) // 2]
    files = {"image": ("q.png", turned_drive.pngs[index], "image/png")}
    found = client.post(f"/v1/maps/{m['id']}/relocalize", files=files).json()
    assert found["distance"] < 1e-2 and found["session_id"] == sid

    # a bundle carries where the turn came from, and its import keeps it
    bundle = client.get(f"/v1/maps/{m['id']}/export").content
    imported = client.post(
        "/v1/maps/import", files={"bundle": ("b.zip", bundle, "application/zip")}, data={"name": "copy"}
    )
    assert imported.status_code == 201, imported.text
    copy = client.get(f"/v1/maps/{imported.json()['id']}/sessions").json()["data"][0]
    assert (copy["mount_source"], copy["mount_since_index"], copy["mount_pairs"]) == ("estimated", 16, s["mount_pairs"])
    assert (copy["camera"]["mount_yaw_deg"], copy["camera"]["mount_pitch_deg"]) == (yaw, pitch)

    declared_camera = {**turned_drive.camera, "mount_yaw_deg": 0.0}
    declared = client.post(
        f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "declared", "camera": declared_camera}
    ).json()
    assert declared["mount_source"] == "declared"  # declared straight ahead, and kept so
    for start, stop in ((0, 16), (16, 32)):
        assert upload(client, declared["id"], turned_drive, start, stop).status_code == 200
    kept = client.get(f"/v1/sessions/{declared['id']}").json()
    assert kept["mount_source"] == "declared" and kept["camera"]["mount_yaw_deg"] is None

    off = make_client(mount_estimate_pairs=0)
    plain = off.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "off", "camera": turned_drive.camera}).json()
    for start, stop in ((0, 16), (16, 32)):
        assert upload(off, plain["id"], turned_drive, start, stop).status_code == 200
    assert off.get(f"/v1/sessions/{plain['id']}").json()["mount_source"] is None


@pytest.fixture(scope="module")
def other_street(tmp_path_factory: pytest.TempPathFactory) -> Drive:
    """32 frames of another procedural street (another world seed) at 416x128."""
    root = tmp_path_factory.mktemp("other street")
    tiny_drive(root, "00", seed=11, frames=32, width=416, height=128)
    return Drive.open(root, "00")


def test_a_query_ends_turned_as_its_nearest_keyframes_session_not_as_the_maps_usual_one(
    client: TestClient, drive: Drive, other_street: Drive
) -> None:
    """A query that says nothing of its turn is embedded first as the map's usual session (the
    one with the most keyframes, here on another street) is turned, and again where its nearest
    keyframe's session is turned otherwise: a frame of the smaller, straight session still
    finds itself."""
    m = client.post("/v1/maps", json={"name": "two turns"}).json()
    turned_camera = {**other_street.camera, "mount_yaw_deg": 4.0, "mount_pitch_deg": -3.0}
    big = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "big", "camera": turned_camera}).json()
    big_body = upload(client, big["id"], other_street, 0, 32).json()
    small = client.post(
        f"/v1/maps/{m['id']}/sessions",
        json={"vehicle_id": "small", "camera": {**drive.camera, "mount_yaw_deg": 0.0}},
    ).json()
    body = upload(client, small["id"], drive, 0, 8).json()
    kfs = [f for f in body["frames"] if f["keyframe_id"] is not None]
    assert 0 < body["keyframes_added"] < big_body["keyframes_added"]  # the big session is the map's usual one
    for kf in kfs:
        for data in ({}, {"camera": json.dumps(drive.camera)}):
            files = {"image": ("q.png", drive.pngs[kf["index"]], "image/png")}
            found = client.post(f"/v1/maps/{m['id']}/relocalize", files=files, data=data).json()
            assert found["keyframe_id"] == kf["keyframe_id"] and found["distance"] < 1e-2, (kf, data)
