"""The index survives restarts and losses (the database is the truth), and a real server runs."""

import httpx
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.utils.service import Drive, frames_form, loopback_server, service_settings


def _upload(client: TestClient, drive: Drive, name: str) -> tuple[int, dict]:
    m = client.post("/v1/maps", json={"name": name}).json()
    sid = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": drive.camera}).json()["id"]
    files, data = frames_form(drive, 0, 24)
    body = client.post(f"/v1/sessions/{sid}/frames", files=files, data=data).json()
    return m["id"], body


def _ask(client: TestClient, map_id: int, png: bytes) -> dict:
    r = client.post(f"/v1/maps/{map_id}/relocalize", files={"image": ("q.png", png, "image/png")})
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.parametrize("damage", ["none", "missing", "corrupt"])
def test_index_is_rebuilt_or_caught_up_after_a_restart(make_client, data_dir, drive: Drive, damage: str) -> None:
    first = make_client()
    map_id, _ = _upload(first, drive, "persist")
    before = _ask(first, map_id, drive.pngs[17])
    first.__exit__(None, None, None)  # shutdown saves every index
    path = data_dir / "indexes" / f"map_{map_id}.faiss"
    if damage == "missing":
        path.unlink()
    elif damage == "corrupt":
        path.write_bytes(b"\x00garbage" * 100)
    second = make_client()
    after = _ask(second, map_id, drive.pngs[17])
    assert after["keyframe_id"] == before["keyframe_id"]
    assert after["distance"] == pytest.approx(before["distance"], abs=1e-6)
    report = second.app.state.services.index.report(map_id)  # type: ignore[attr-defined]
    assert report is not None
    assert report.outcome == ("loaded" if damage == "none" else "rebuilt"), report


def test_keyframes_committed_after_the_last_save_are_caught_up(make_client, data_dir, drive: Drive) -> None:
    first = make_client(index_save_every=10_000)
    map_id, _ = _upload(first, drive, "catchup")
    first.app.state.services.index.save(map_id)  # type: ignore[attr-defined]
    m2 = first.post(f"/v1/maps/{map_id}/sessions", json={"vehicle_id": "w", "camera": drive.camera}).json()["id"]
    files, data = frames_form(drive, 0, 24)
    first.post(f"/v1/sessions/{m2}/frames", files=files, data=data)
    # a crash now: the saved index lacks the second session's keyframes
    first.app.state.services.engine.dispose()  # type: ignore[attr-defined]
    clients = make_client()
    total = clients.get(f"/v1/maps/{map_id}").json()["keyframe_count"]
    index = clients.app.state.services.index  # type: ignore[attr-defined]
    _ask(clients, map_id, drive.pngs[5])
    assert index.index(map_id).ntotal == total


def test_real_uvicorn_on_loopback(migrated_url: str, data_dir, pipeline, drive: Drive) -> None:
    app = create_app(service_settings(data_dir, migrated_url), pipeline=pipeline)
    with loopback_server(app) as url, httpx.Client(base_url=url, timeout=30) as http:
        assert http.get("/health").json()["status"] == "ok"
        m = http.post("/v1/maps", json={"name": "live"}).json()
        sid = http.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": drive.camera}).json()["id"]
        files, data = frames_form(drive, 0, 8)
        r = http.post(f"/v1/sessions/{sid}/frames", files=files, data=data, headers={"Idempotency-Key": "a"})
        assert r.status_code == 200
        assert len(r.json()["frames"]) == 8
        too_big = http.post(
            f"/v1/sessions/{sid}/frames", content=b"x" * (65 << 20), headers={"content-type": "multipart/form-data"}
        )
        assert too_big.status_code == 413
