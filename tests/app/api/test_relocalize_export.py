import hashlib
import io
import json
import zipfile

import numpy as np
import pytest
from fastapi.testclient import TestClient

from models import geometry as G
from models.bundle import OfflineMap, unpack_bundle
from models.data.kitti import read_kitti_poses, read_tum_trajectory
from tests.utils.service import Drive, frames_form


@pytest.fixture
def mapped(client: TestClient, session_id: int, drive: Drive) -> dict:
    """The drive uploaded into one map: its ids and the upload's answer."""
    files, data = frames_form(drive, 0, 32)
    body = client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data).json()
    map_id = client.get(f"/v1/sessions/{session_id}").json()["map_id"]
    return {"map_id": map_id, "session_id": session_id, "body": body}


def relocalize(client: TestClient, map_id: int, png: bytes, **form) -> dict:
    r = client.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", png, "image/png")}, data=form)
    assert r.status_code == 200, r.text
    return r.json()


def test_a_keyframe_finds_itself(client: TestClient, mapped: dict, drive: Drive) -> None:
    frames = mapped["body"]["frames"]
    kf = next(f for f in frames[5:] if f["keyframe_id"] is not None)
    ans = relocalize(client, mapped["map_id"], drive.pngs[kf["index"]], k=3)
    assert ans["keyframe_id"] == kf["keyframe_id"]
    assert ans["distance"] < 1e-2  # JPEG storage: the keyframe's own embedding is not bit-exact
    assert len(ans["candidates"]) == 3
    assert ans["candidates"][0]["keyframe_id"] == kf["keyframe_id"]
    assert [c["distance"] for c in ans["candidates"]] == sorted(c["distance"] for c in ans["candidates"])
    assert ans["method"] == "loose"
    assert ans["refined"] is True and ans["refinement"] == "pair"
    assert ans["places_verified"] == 1  # a match that stands out, whose pair holds: no other place asked
    # a keyframe against itself is the same viewpoint: the answer is the keyframe's pose
    np.testing.assert_allclose(np.array(ans["pose"])[[3, 7, 11]], np.array(kf["pose"])[[3, 7, 11]], atol=0.15)


def test_a_query_asked_again_reads_its_keyframes_image_from_memory_and_answers_the_same(
    client: TestClient, mapped: dict, drive: Drive
) -> None:
    cache = client.app.state.services.keyframe_images
    query = next(f["index"] for f in mapped["body"]["frames"][10:] if f["keyframe_id"] is None)
    first = relocalize(client, mapped["map_id"], drive.pngs[query])
    hits, misses = cache.hits, cache.misses
    again = relocalize(client, mapped["map_id"], drive.pngs[query])
    assert again["keyframe_id"] == first["keyframe_id"] and again["refinement"] == first["refinement"] == "pair"
    assert cache.misses == misses and cache.hits > hits  # the decoded image, not the database's JPEG
    np.testing.assert_allclose(again["pose"], first["pose"], atol=1e-9)


def test_a_frame_between_keyframes_is_placed_near_its_true_pose(client: TestClient, mapped: dict, drive: Drive) -> None:
    frames = mapped["body"]["frames"]
    est = G.to_homogeneous(np.array([f["pose"] for f in frames]))
    gt = np.stack([G.relative_pose(drive.poses[0], p) for p in drive.poses])
    query = next(f["index"] for f in frames[10:] if f["keyframe_id"] is None)
    ans = relocalize(client, mapped["map_id"], drive.pngs[query])
    kf_index = next(f["index"] for f in frames if f["keyframe_id"] == ans["keyframe_id"])
    assert abs(kf_index - query) <= 3
    # the answer is in the map frame, i.e. the VO frame of the upload: compare with the upload's pose
    pose = G.to_homogeneous(np.array(ans["pose"]))
    assert np.linalg.norm(pose[:3, 3] - est[query][:3, 3]) < 1.0
    # and the uploaded trajectory itself is near the ground truth this early in the drive
    assert np.linalg.norm(est[query][:3, 3] - gt[query][:3, 3]) < 2.0


def test_tight_method_regresses_a_pose(client: TestClient, mapped: dict, drive: Drive) -> None:
    from app.services.mapbuilder import MapBuilder
    from app.services.relocalize import RelocHeads

    url = f"/v1/maps/{mapped['map_id']}/relocalize"
    early = client.post(url, files={"image": ("q.png", drive.pngs[12], "image/png")}, data={"method": "tight"})
    assert early.status_code == 409 and early.json()["code"] == "head_not_ready"  # queries never train
    builder = MapBuilder(client.app.state.services)  # type: ignore[attr-defined]
    heads = client.app.state.services.settings.data_dir / "heads"  # type: ignore[attr-defined]
    builder._stop.set()  # a worker that is shutting down trains nothing and writes nothing
    assert not builder.train_one_head() and not list(heads.glob("*.pt"))
    builder._stop.clear()
    version = client.get(f"/v1/maps/{mapped['map_id']}").json()["encoder_version"]
    services = client.app.state.services  # type: ignore[attr-defined]
    stopped = RelocHeads(heads).train(services, mapped["map_id"], version, should_stop=lambda: True)
    assert stopped is None and not list(heads.glob("*")), "a stopped training leaves no file behind"
    # a head of the old format (a plain regressor), trained on more keyframes than the map has:
    # it must not be served, and must not stop the worker from training one that can be
    heads.mkdir(parents=True, exist_ok=True)
    old = heads / f"map_{mapped['map_id']}_{version}_99999.pt"
    old.write_bytes(b"format 1")
    early = client.post(url, files={"image": ("q.png", drive.pngs[12], "image/png")}, data={"method": "tight"})
    assert early.status_code == 409 and early.json()["code"] == "head_not_ready"
    assert builder.train_one_head() and not builder.train_one_head()  # trained once, then up to date
    assert not old.exists(), "the old-format head is replaced"
    ans = relocalize(client, mapped["map_id"], drive.pngs[12], method="tight")
    assert ans["method"] == "tight"
    assert len(ans["pose"]) == 12
    pose = np.array(ans["pose"]).reshape(3, 4)
    np.testing.assert_allclose(pose[:, :3] @ pose[:, :3].T, np.eye(3), atol=1e-4)
    # the head was trained on this map's keyframes: a keyframe's own image lands near its pose
    loose = np.array(relocalize(client, mapped["map_id"], drive.pngs[12])["pose"]).reshape(3, 4)
    assert np.linalg.norm(pose[:, 3] - loose[:, 3]) < 2.0, (pose[:, 3], loose[:, 3])
    # an optimisation moves the poses (a new revision): the head trained on the old ones is retrained
    from app.db import repositories as repo
    from app.db.engine import begin_write

    with services.sessions() as db:
        begin_write(db)
        revision = repo.bump_revision(db, map_id=mapped["map_id"])
        db.commit()
    assert builder.train_one_head() and not builder.train_one_head()
    assert [p.name.split("_r")[1].split("_")[0] for p in heads.glob("*.pt")] == [str(revision)]


def test_the_background_worker_trains_heads_only_while_uploads_pause(client: TestClient, mapped: dict) -> None:
    import threading

    from app.services.mapbuilder import MapBuilder

    services = client.app.state.services  # type: ignore[attr-defined]
    heads = services.settings.data_dir / "heads"
    builder = MapBuilder(services)
    builder._background = threading.current_thread()  # this thread plays `atdn serve`'s
    builder.head_quiet_s = 30.0
    with services.activity.upload():
        assert not builder.train_one_head(), "no training while an upload is in flight"
    assert not builder.train_one_head(), "nor until uploads have paused for head_quiet_s"
    assert not list(heads.glob("*.pt"))
    # an upload that starts during a training stops it, and nothing is written
    builder.head_quiet_s = 0.0
    result: list[bool] = []
    training = threading.Thread(target=lambda: result.append(builder.train_one_head()))
    builder._background = training
    training.start()
    threading.Event().wait(0.3)
    with services.activity.upload():
        training.join(60)
    assert result == [False] and not list(heads.glob("*")), "an interrupted training leaves no file"
    # once the uploads pause, the head is trained
    builder._background = threading.current_thread()
    assert builder.train_one_head() and len(list(heads.glob("*.pt"))) == 1


def test_another_vehicles_wider_camera_is_seen_through_the_maps_when_it_sends_its_intrinsics(
    client: TestClient, mapped: dict, drive: Drive
) -> None:
    import cv2

    from models.data.kitti import Intrinsics
    from models.data.synth.conditions import CameraRig
    from models.views import to_camera

    frames = mapped["body"]["frames"]
    kf = next(f for f in frames[8:] if f["keyframe_id"] is not None)
    ours = Intrinsics(**drive.camera)
    # the keyframe as a camera 95 degrees wide would have taken it from the same place
    wide = CameraRig(fov_deg=95).intrinsics(ours)
    rgb = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(drive.pngs[kf["index"]], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )
    png = cv2.imencode(".png", cv2.cvtColor(to_camera(rgb[None], ours, wide)[0], cv2.COLOR_RGB2BGR))[1].tobytes()
    told = relocalize(client, mapped["map_id"], png, camera=json.dumps(wide.as_dict()))
    untold = relocalize(client, mapped["map_id"], png)
    assert told["keyframe_id"] == kf["keyframe_id"]
    # seen through the map's camera the wide frame is the keyframe again, to two resamplings
    assert told["distance"] < 0.05 < untold["distance"]


def test_a_narrow_lens_is_matched_in_its_own_view_of_the_map_once_that_view_is_built(
    client: TestClient, mapped: dict, drive: Drive
) -> None:
    import cv2

    from models.data.kitti import Intrinsics
    from models.data.synth.conditions import CameraRig
    from models.views import to_camera

    services = client.app.state.services  # type: ignore[attr-defined]
    views = services.lens_views
    frames = mapped["body"]["frames"]
    kf = next(f for f in frames[8:] if f["keyframe_id"] is not None)
    ours = Intrinsics(**drive.camera)
    tele = CameraRig(fov_deg=60).intrinsics(ours)

    def as_tele(index: int) -> bytes:
        rgb = cv2.cvtColor(
            cv2.imdecode(np.frombuffer(drive.pngs[index], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
        )
        return cv2.imencode(".png", cv2.cvtColor(to_camera(rgb[None], ours, tele)[0], cv2.COLOR_RGB2BGR))[1].tobytes()

    # the first query queues the map's view and is answered through the encoder's camera
    tele_form = {"camera": json.dumps(tele.as_dict())}
    first = relocalize(client, mapped["map_id"], as_tele(kf["index"]), **tele_form)
    assert first["view"] == "pending"
    assert relocalize(client, mapped["map_id"], drive.pngs[kf["index"]])["view"] == "encoder"
    assert views.wait_idle(120)
    (view,) = views.held()
    keyframe_ids = [f["keyframe_id"] for f in frames if f["keyframe_id"] is not None]
    assert view.ready and view.ids.tolist() == keyframe_ids
    # then in the view: the keyframe cropped to the lens is the query again, to its JPEG
    told = relocalize(client, mapped["map_id"], as_tele(kf["index"]), **tele_form)
    assert told["view"] == "lens" and told["keyframe_id"] == kf["keyframe_id"]
    # (0.10 against 0.47 through the encoder's camera, and the next keyframe's 0.23)
    assert told["distance"] < 0.25 * first["distance"]
    # asked again with nothing new, the view's searchable form is the one taken before
    taken = views.held()[0].taken
    assert taken is not None and relocalize(client, mapped["map_id"], as_tele(kf["index"]), **tele_form) == told
    assert views.held()[0].taken is taken
    # keyframes committed later (a second vehicle) are caught up by the next query itself
    other = client.post(f"/v1/maps/{mapped['map_id']}/sessions", json={"vehicle_id": "car-2", "camera": drive.camera})
    files, data = frames_form(drive, 0, 16)
    added = client.post(f"/v1/sessions/{other.json()['id']}/frames", files=files, data=data).json()
    new_ids = [f["keyframe_id"] for f in added["frames"] if f["keyframe_id"] is not None]
    assert new_ids
    again = relocalize(client, mapped["map_id"], as_tele(kf["index"]), **tele_form)
    assert again["view"] == "lens" and set(new_ids) <= set(views.held()[0].ids.tolist())
    # more of them than a query catches up goes back to the builder, and the query meanwhile
    # through the encoder's camera
    views.catch_up_max = 0
    third = client.post(f"/v1/maps/{mapped['map_id']}/sessions", json={"vehicle_id": "car-3", "camera": drive.camera})
    added = client.post(f"/v1/sessions/{third.json()['id']}/frames", files=files, data=data).json()
    later_ids = [f["keyframe_id"] for f in added["frames"] if f["keyframe_id"] is not None]
    assert relocalize(client, mapped["map_id"], as_tele(kf["index"]), **tele_form)["view"] == "pending"
    assert views.wait_idle(120) and set(later_ids) <= set(views.held()[0].ids.tolist())
    assert relocalize(client, mapped["map_id"], as_tele(kf["index"]), **tele_form)["view"] == "lens"
    metrics = client.get("/metrics").text
    assert "atdn_lens_view_builds_total 2.0" in metrics  # the build and the catch-up behind it
    assert 'atdn_lens_view_queries_total{outcome="view"} 4.0' in metrics
    assert 'atdn_lens_view_queries_total{outcome="pending"} 2.0' in metrics
    # a deleted map's views go with it
    assert client.delete(f"/v1/maps/{mapped['map_id']}").status_code == 204
    assert views.held() == []


def test_a_query_from_the_encoders_camera_is_matched_in_the_view_of_a_map_built_with_a_narrow_lens(
    client: TestClient, drive: Drive
) -> None:
    import dataclasses

    import cv2

    from models.data.kitti import Intrinsics
    from models.data.synth.conditions import CameraRig
    from models.views import to_camera

    ours = Intrinsics(**drive.camera)
    tele = CameraRig(fov_deg=60).intrinsics(ours)

    def as_tele(png: bytes) -> bytes:
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return cv2.imencode(".png", cv2.cvtColor(to_camera(rgb[None], ours, tele)[0], cv2.COLOR_RGB2BGR))[1].tobytes()

    van = dataclasses.replace(drive, pngs=[as_tele(p) for p in drive.pngs], camera=tele.as_dict())
    m = client.post("/v1/maps", json={"name": "van's street"}).json()
    s = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "van", "camera": van.camera}).json()
    files, data = frames_form(van, 0, 32)
    frames = client.post(f"/v1/sessions/{s['id']}/frames", files=files, data=data).json()["frames"]
    kf = next(f for f in frames[8:] if f["keyframe_id"] is not None)
    # a car's frame of that place, sent with the car's camera: the van's view of the map is built
    first = relocalize(client, m["id"], drive.pngs[kf["index"]], camera=json.dumps(drive.camera))
    assert first["view"] == "pending"
    assert client.app.state.services.lens_views.wait_idle(120)  # type: ignore[attr-defined]
    told = relocalize(client, m["id"], drive.pngs[kf["index"]], camera=json.dumps(drive.camera))
    # the car's frame cropped to the van's lens is the van's keyframe again, to its JPEG
    assert told["view"] == "lens" and told["keyframe_id"] == kf["keyframe_id"]
    assert told["distance"] < 0.25 * first["distance"], (told["distance"], first["distance"])


def test_without_lens_views_a_narrow_lens_is_matched_through_the_encoders_camera(make_client, drive: Drive) -> None:  # type: ignore[no-untyped-def]
    from models.data.kitti import Intrinsics
    from models.data.synth.conditions import CameraRig

    client = make_client(lens_views=0)
    m = client.post("/v1/maps", json={"name": "street"}).json()
    s = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "car-1", "camera": drive.camera}).json()
    files, data = frames_form(drive, 0, 12)
    assert client.post(f"/v1/sessions/{s['id']}/frames", files=files, data=data).status_code == 200
    tele = CameraRig(fov_deg=60).intrinsics(Intrinsics(**drive.camera))
    ans = relocalize(client, m["id"], drive.pngs[6], camera=json.dumps(tele.as_dict()))
    assert ans["view"] == "encoder" and client.app.state.services.lens_views.held() == []  # type: ignore[attr-defined]


def test_relocalize_errors(client: TestClient, mapped: dict, drive: Drive) -> None:
    url = f"/v1/maps/{mapped['map_id']}/relocalize"
    png = {"image": ("q.png", drive.pngs[3], "image/png")}
    assert client.post(url, files=png, data={"method": "magic"}).status_code == 422
    assert client.post(url, files=png, data={"k": 0}).status_code == 422
    r = client.post(url, files={"image": ("q.png", b"nope", "image/png")})
    assert r.status_code == 422
    assert "q.png: not a PNG or JPEG image" in r.json()["detail"]
    assert client.post("/v1/maps/987654/relocalize", files=png).status_code == 404
    empty = client.post("/v1/maps", json={"name": "empty"}).json()
    r = client.post(f"/v1/maps/{empty['id']}/relocalize", files=png)
    assert r.status_code == 404
    assert "no keyframes" in r.json()["detail"]


def test_exports(client: TestClient, mapped: dict, tmp_path) -> None:
    map_id = mapped["map_id"]
    keyframes = [f for f in mapped["body"]["frames"] if f["keyframe_id"] is not None]
    kitti = client.get(f"/v1/maps/{map_id}/export", params={"format": "kitti"})
    assert kitti.status_code == 200
    assert "attachment" in kitti.headers["content-disposition"]
    (tmp_path / "k.txt").write_text(kitti.text)
    poses = read_kitti_poses(tmp_path / "k.txt")
    np.testing.assert_allclose(poses, G.to_homogeneous(np.array([f["pose"] for f in keyframes])), atol=1e-8)
    (tmp_path / "k.tum").write_text(client.get(f"/v1/maps/{map_id}/export", params={"format": "tum"}).text)
    stamps, tum_poses = read_tum_trajectory(tmp_path / "k.tum")
    assert len(stamps) == len(keyframes)
    np.testing.assert_allclose(tum_poses, poses, atol=1e-6)
    js = client.get(f"/v1/maps/{map_id}/export", params={"format": "json"}).json()
    assert [k["id"] for k in js["keyframes"]] == [f["keyframe_id"] for f in keyframes]
    assert js["sessions"][0]["vehicle_id"] == "car-1"
    assert client.get(f"/v1/maps/{map_id}/export", params={"format": "rar"}).status_code == 422


def _cam_from_world(pose12: list[float]) -> np.ndarray:
    """COLMAP's (3, 4) world-to-camera pose of one of the API's camera-to-map poses."""
    return G.se3_inverse(G.to_homogeneous(np.array(pose12)))[:3]


def test_colmap_export_reads_back_with_pycolmap(client: TestClient, mapped: dict, tmp_path) -> None:
    import cv2
    import pycolmap

    from app.db import repositories as repo
    from app.db.engine import begin_write

    map_id = mapped["map_id"]
    # the keyframes' map poses moved off their raw VO poses, as an optimisation would: the
    # export must carry the map-frame pose, not the session's own
    services = client.app.state.services  # type: ignore[attr-defined]
    shift = G.make_pose(G.so3_exp(np.array([0.02, -0.3, 0.01])), np.array([4.0, -1.0, 7.5]))
    with services.sessions() as db:
        begin_write(db)
        kfs = repo.keyframe_poses_after(db, map_id=map_id, after_id=-1)
        repo.set_keyframe_poses(
            db, poses={int(k): shift @ G.to_homogeneous(p) for k, p in zip(kfs.ids, kfs.poses, strict=True)}
        )
        db.commit()
    keyframes = client.get(f"/v1/maps/{map_id}/keyframes", params={"limit": 1000}).json()["data"]
    assert keyframes and all(not np.allclose(k["pose"], k["pose_session"], atol=1e-3) for k in keyframes)

    r = client.get(f"/v1/maps/{map_id}/export", params={"format": "colmap"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    assert f'filename="map_{map_id}.colmap.zip"' in r.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        z.extractall(tmp_path / "colmap")
    model = pycolmap.Reconstruction()
    model.read_text(str(tmp_path / "colmap"))

    camera = client.get(f"/v1/sessions/{mapped['session_id']}").json()["camera"]
    (cam,) = model.cameras.values()
    first = cv2.imread(str(tmp_path / "colmap" / "images" / f"{keyframes[0]['id']}.jpg"))
    assert cam.model == pycolmap.CameraModelId.PINHOLE
    assert (cam.width, cam.height) == (first.shape[1], first.shape[0]) == (416, 128)
    # the drive is at the stored size, so the intrinsics are the session's, moved half a pixel
    np.testing.assert_allclose(
        cam.params, [camera["fx"], camera["fy"], camera["cx"] + 0.5, camera["cy"] + 0.5], atol=1e-9
    )

    images = {img.name: img for img in model.images.values()}
    assert set(images) == {f"{k['id']}.jpg" for k in keyframes}
    for k in keyframes:
        img = images[f"{k['id']}.jpg"]
        assert img.image_id == k["id"] and img.camera_id == cam.camera_id
        assert (tmp_path / "colmap" / "images" / img.name).is_file()
        np.testing.assert_allclose(img.cam_from_world().matrix(), _cam_from_world(k["pose"]), atol=1e-5)
        # and the camera centre is where the API says the camera is
        np.testing.assert_allclose(img.projection_center(), np.array(k["pose"]).reshape(3, 4)[:, 3], atol=1e-5)
    assert model.num_points3D() == 0
    assert (tmp_path / "colmap" / "points3D.txt").read_text().startswith("# 3D point list")

    # a map with no keyframes yet is a well-formed, empty model
    empty = client.post("/v1/maps", json={"name": "empty"}).json()
    r = client.get(f"/v1/maps/{empty['id']}/export", params={"format": "colmap"})
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        assert sorted(z.namelist()) == ["cameras.txt", "images.txt", "points3D.txt"]
        z.extractall(tmp_path / "empty")
    model = pycolmap.Reconstruction()
    model.read_text(str(tmp_path / "empty"))
    assert (model.num_cameras(), model.num_images()) == (0, 0)


def test_bundle_round_trip_answers_as_the_original(client: TestClient, mapped: dict, drive: Drive, tmp_path) -> None:
    map_id = mapped["map_id"]
    r = client.get(f"/v1/maps/{map_id}/export", params={"format": "bundle"})
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/zip"
    z = zipfile.ZipFile(io.BytesIO(r.content))
    names = set(z.namelist())
    assert {"manifest.json", "keyframes.json", "sessions.json", "embeddings.npy", "index.faiss", "mapper.pt"} <= names
    manifest = json.loads(z.read("manifest.json"))
    n = mapped["body"]["keyframes_added"]
    assert manifest["counts"]["keyframes"] == n
    assert len([x for x in names if x.startswith("images/")]) == n

    imported = client.post(
        "/v1/maps/import", files={"bundle": ("m.zip", r.content, "application/zip")}, data={"name": "copy"}
    )
    assert imported.status_code == 201, imported.text
    copy = imported.json()
    assert copy["name"] == "copy"
    assert copy["keyframe_count"] == n
    assert copy["id"] != map_id
    for q in (7, 19, 26):
        a = relocalize(client, map_id, drive.pngs[q])
        b = relocalize(client, copy["id"], drive.pngs[q])
        assert b["distance"] == pytest.approx(a["distance"], abs=1e-5)
        np.testing.assert_allclose(b["pose"], a["pose"], atol=1e-5)
        np.testing.assert_allclose(
            [c["pose"] for c in b["candidates"]], [c["pose"] for c in a["candidates"]], atol=1e-6
        )
    # an imported session is closed: its drive ended where it was exported
    sid = client.get(f"/v1/maps/{copy['id']}/keyframes").json()["data"][0]["session_id"]
    original = client.get(f"/v1/sessions/{mapped['session_id']}").json()
    assert client.get(f"/v1/sessions/{sid}").json()["camera"] == original["camera"]
    files, data = frames_form(drive, 0, 1)
    assert client.post(f"/v1/sessions/{sid}/frames", files=files, data=data).status_code == 409

    # and a vehicle relocalizes from the bundle alone, with no server
    (tmp_path / "m.zip").write_bytes(r.content)
    offline = OfflineMap.load(unpack_bundle(tmp_path / "m.zip", tmp_path / "m"))
    off = offline.relocalize(_rgb(drive.pngs[19]))
    server = relocalize(client, map_id, drive.pngs[19])
    assert off.keyframe_id == server["keyframe_id"]
    assert off.distance == pytest.approx(server["distance"], abs=1e-4)


def test_the_tight_head_travels_with_the_bundle(client: TestClient, mapped: dict, drive: Drive) -> None:
    from app.services.relocalize import heads_of

    services = client.app.state.services  # type: ignore[attr-defined]
    map_id = mapped["map_id"]
    version = client.get(f"/v1/maps/{map_id}").json()["encoder_version"]
    heads_of(services).train(services, map_id, version)  # the worker's job, done here (a no-op if done)
    r = client.get(f"/v1/maps/{map_id}/export", params={"format": "bundle"})
    z = zipfile.ZipFile(io.BytesIO(r.content))
    manifest = json.loads(z.read("manifest.json"))
    assert "reloc_head.pt" in z.namelist() and manifest["reloc_head"]["file"] == "reloc_head.pt"
    assert manifest["reloc_head"]["keyframes"] == mapped["body"]["keyframes_added"]

    # a head that is not one refuses the whole import, and leaves no map behind
    members = {n: z.read(n) for n in z.namelist()}
    members["reloc_head.pt"] = b"not a head"
    manifest["checksums"]["reloc_head.pt"] = hashlib.sha256(b"not a head").hexdigest()
    members["manifest.json"] = json.dumps(manifest).encode()
    before = client.get("/v1/maps").json()["count"]
    bundle = ("m.zip", _bundle_with(members), "application/zip")
    bad = client.post("/v1/maps/import", files={"bundle": bundle}, data={"name": "with a bad head"})
    assert bad.status_code == 422 and "reloc_head.pt is not a usable relocalization head" in bad.json()["detail"]
    assert client.get("/v1/maps").json()["count"] == before

    copy = client.post(
        "/v1/maps/import", files={"bundle": ("m.zip", r.content, "application/zip")}, data={"name": "with its head"}
    ).json()
    for q in (7, 19):  # no training on the copy: its head came in the bundle
        a = relocalize(client, map_id, drive.pngs[q], method="tight")
        b = relocalize(client, copy["id"], drive.pngs[q], method="tight")
        np.testing.assert_allclose(b["pose"], a["pose"], atol=1e-5)
    # deleting the map removes its head
    assert client.delete(f"/v1/maps/{copy['id']}").status_code == 204
    assert not list((services.settings.data_dir / "heads").glob(f"map_{copy['id']}_*.pt"))


def _rgb(png: bytes) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _bundle_with(content: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in content.items():
            z.writestr(name, data)
    return buf.getvalue()


def test_hostile_bundles_are_refused(client: TestClient, mapped: dict) -> None:
    good = zipfile.ZipFile(io.BytesIO(client.get(f"/v1/maps/{mapped['map_id']}/export").content))
    members = {n: good.read(n) for n in good.namelist()}
    before = client.get("/v1/maps").json()["count"]

    def post(data: bytes):
        return client.post(
            "/v1/maps/import", files={"bundle": ("b.zip", data, "application/zip")}, data={"name": "evil"}
        )

    r = post(b"this is not a zip")
    assert r.status_code == 422
    assert "not a zip" in r.json()["detail"]
    r = post(_bundle_with({**members, "../../etc/passwd": b"x"}))
    assert r.status_code == 422
    assert "not part of the bundle format" in r.json()["detail"]
    tampered = dict(members)
    tampered["keyframes.json"] = members["keyframes.json"].replace(b"[", b"[ ", 1)
    r = post(_bundle_with(tampered))
    assert r.status_code == 422
    assert "checksum" in r.json()["detail"]
    r = post(_bundle_with({k: v for k, v in members.items() if k != "mapper.pt"}))
    assert r.status_code == 422
    assert "lacks mapper.pt" in r.json()["detail"]
    assert client.get("/v1/maps").json()["count"] == before


def _resealed(members: dict[str, bytes], **changed: bytes) -> bytes:
    """The bundle with some members replaced and the manifest's checksums made to match them."""
    import hashlib
    import json

    out = {**members, **changed}
    manifest = json.loads(out["manifest.json"])
    for name, data in changed.items():
        if name != "manifest.json":
            manifest["checksums"][name] = hashlib.sha256(data).hexdigest()
    out["manifest.json"] = json.dumps(manifest).encode()
    return _bundle_with(out)


def test_malformed_bundle_tables_are_422_not_500(client: TestClient, mapped: dict) -> None:
    import json

    good = zipfile.ZipFile(io.BytesIO(client.get(f"/v1/maps/{mapped['map_id']}/export").content))
    members = {n: good.read(n) for n in good.namelist()}
    before = client.get("/v1/maps").json()["count"]
    sessions = json.loads(members["sessions.json"])
    keyframes = json.loads(members["keyframes.json"])
    manifest = json.loads(members["manifest.json"])

    cases = {
        "sessions not a list": _resealed(members, **{"sessions.json": b'{"a": 1}'}),
        "session without camera": _resealed(
            members, **{"sessions.json": json.dumps([{k: v for k, v in sessions[0].items() if k != "camera"}]).encode()}
        ),
        "keyframe without id": _resealed(
            members,
            **{"keyframes.json": json.dumps([{k: v for k, v in kf.items() if k != "id"} for kf in keyframes]).encode()},
        ),
        "manifest without models": _bundle_with(
            {**members, "manifest.json": json.dumps({k: v for k, v in manifest.items() if k != "models"}).encode()}
        ),
        "mapper.pt not a checkpoint": _resealed(members, **{"mapper.pt": b"\x80\x04not a torch checkpoint"}),
        "camera turned by words": _resealed(
            members,
            **{
                "sessions.json": json.dumps(
                    [{**sessions[0], "camera": {**sessions[0]["camera"], "mount_yaw_deg": "left"}}]
                ).encode()
            },
        ),
        "camera turned sideways": _resealed(
            members,
            **{
                "sessions.json": json.dumps(
                    [{**sessions[0], "camera": {**sessions[0]["camera"], "mount_pitch_deg": 90.0}}]
                ).encode()
            },
        ),
        "a turn from nowhere": _resealed(
            members, **{"sessions.json": json.dumps([{**sessions[0], "mount_source": "guessed"}]).encode()}
        ),
        "a turn from minus one pair": _resealed(
            members,
            **{"sessions.json": json.dumps([{**sessions[0], "mount_source": "estimated", "mount_pairs": -1}]).encode()},
        ),
    }
    for what, data in cases.items():
        r = client.post("/v1/maps/import", files={"bundle": ("b.zip", data, "application/zip")})
        assert r.status_code == 422, (what, r.status_code, r.text)
        assert r.json()["code"] == "invalid_input", (what, r.text)
    assert client.get("/v1/maps").json()["count"] == before  # nothing half-imported


def test_a_bundle_is_one_snapshot_even_while_an_upload_commits(
    client: TestClient, session_id: int, drive: Drive, monkeypatch
) -> None:
    """An ingest that commits while the bundle is being written is in it whole or not at all."""
    from app.db import repositories as repo
    from app.services import bundles

    files, data = frames_form(drive, 0, 16)
    assert client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data).status_code == 200
    map_id = client.get(f"/v1/sessions/{session_id}").json()["map_id"]
    real = repo.keyframe_images
    committed: list[int] = []

    def upload_meanwhile(db, *, map_id):  # type: ignore[no-untyped-def]
        if not committed:  # another vehicle's batch commits between the tables and the images
            files, data = frames_form(drive, 16, 32)
            r = client.post(f"/v1/sessions/{session_id}/frames", files=files, data=data)
            committed.extend(f["keyframe_id"] for f in r.json()["frames"] if f["keyframe_id"] is not None)
        return real(db, map_id=map_id)

    monkeypatch.setattr(bundles.repo, "keyframe_images", upload_meanwhile)
    z = zipfile.ZipFile(io.BytesIO(client.get(f"/v1/maps/{map_id}/export").content))
    assert committed  # the concurrent batch did add keyframes
    ids = {kf["id"] for kf in json.loads(z.read("keyframes.json"))}
    images = {int(n.split("/")[1].split(".")[0]) for n in z.namelist() if n.startswith("images/")}
    assert images == ids and not ids & set(committed)
    manifest = json.loads(z.read("manifest.json"))
    assert manifest["counts"]["keyframes"] == len(ids)
    # the bundle's own index holds exactly its keyframes
    from app.index.map_index import IndexParams, MapIndex

    index = MapIndex.from_bytes(z.read("index.faiss"), params=IndexParams())
    assert set(index.ids().tolist()) == ids
