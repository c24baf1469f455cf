from fastapi.testclient import TestClient

from tests.utils.service import Drive, frames_form


def test_health_reports_database_and_models(client: TestClient, backend: str) -> None:
    r = client.get("/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert body["database"] == backend
    assert set(body["models"]) == {"vo", "mapper", "flow"}
    assert all(body["models"].values())
    assert body["maps"] == 0


def test_map_lifecycle(client: TestClient) -> None:
    r = client.post("/v1/maps", json={"name": "north", "description": "depot loop"})
    assert r.status_code == 201
    m = r.json()
    assert m["name"] == "north"
    assert (m["session_count"], m["frame_count"], m["keyframe_count"]) == (0, 0, 0)
    assert client.get(f"/v1/maps/{m['id']}").json()["description"] == "depot loop"
    client.post("/v1/maps", json={"name": "south"})
    listed = client.get("/v1/maps").json()
    assert listed["count"] == 2
    assert [x["name"] for x in listed["data"]] == ["north", "south"]
    assert client.get("/v1/maps", params={"limit": 1, "offset": 1}).json()["data"][0]["name"] == "south"
    assert client.delete(f"/v1/maps/{m['id']}").status_code == 204
    gone = client.get(f"/v1/maps/{m['id']}")
    assert gone.status_code == 404
    assert gone.json()["detail"] == f"map {m['id']} does not exist"
    assert client.delete(f"/v1/maps/{m['id']}").status_code == 404
    assert client.get("/health").json()["maps"] == 1


def test_map_errors_are_json_with_detail(client: TestClient) -> None:
    client.post("/v1/maps", json={"name": "dup"})
    dup = client.post("/v1/maps", json={"name": "dup"})
    assert dup.status_code == 409
    assert "already exists" in dup.json()["detail"]
    for bad in ({"name": ""}, {"name": "   "}, {}, {"name": "x", "extra": 1}, {"name": "x" * 201}):
        r = client.post("/v1/maps", json=bad)
        assert r.status_code == 422, bad
        assert r.json()["detail"]
    assert client.get("/v1/maps/not-a-number").status_code == 422
    assert client.get("/v1/maps", params={"limit": 0}).status_code == 422


def test_sessions(client: TestClient, drive: Drive) -> None:
    m = client.post("/v1/maps", json={"name": "m"}).json()
    r = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "van-7", "camera": drive.camera})
    assert r.status_code == 201
    s = r.json()
    assert s["map_id"] == m["id"]
    assert s["camera"]["width"] == 416
    assert (s["frame_count"], s["keyframe_count"], s["next_index"]) == (0, 0, 0)
    assert client.get(f"/v1/sessions/{s['id']}").json()["vehicle_id"] == "van-7"
    assert client.get("/v1/sessions/999999").status_code == 404
    assert client.post("/v1/maps/999999/sessions", json={"vehicle_id": "v", "camera": drive.camera}).status_code == 404
    bad_camera = {**drive.camera, "fx": -1}
    assert (
        client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": bad_camera}).status_code == 422
    )
    assert client.get(f"/v1/maps/{m['id']}").json()["session_count"] == 1


def test_openapi_docs_are_served(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for path in (
        "/health",
        "/v1/maps",
        "/v1/maps/{map_id}",
        "/v1/maps/{map_id}/sessions",
        "/v1/sessions/{session_id}/frames",
        "/v1/sessions/{session_id}/trajectory",
        "/v1/maps/{map_id}/keyframes",
        "/v1/keyframes/{keyframe_id}/image",
        "/v1/maps/{map_id}/relocalize",
        "/v1/maps/{map_id}/export",
        "/v1/maps/import",
    ):
        assert path in spec["paths"], path
    assert client.get("/docs").status_code == 200


def test_a_maps_sessions_are_listed_in_pages(client: TestClient, drive: Drive) -> None:
    m = client.post("/v1/maps", json={"name": "fleet"}).json()
    other = client.post("/v1/maps", json={"name": "elsewhere"}).json()
    made = [
        client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": f"car-{k}", "camera": drive.camera}).json()
        for k in range(3)
    ]
    client.post(f"/v1/maps/{other['id']}/sessions", json={"vehicle_id": "stranger", "camera": drive.camera})
    files, data = frames_form(drive, 0, 6)
    assert client.post(f"/v1/sessions/{made[1]['id']}/frames", files=files, data=data).status_code == 200

    listed = client.get(f"/v1/maps/{m['id']}/sessions")
    assert listed.status_code == 200, listed.text
    body = listed.json()
    assert body["count"] == 3
    assert [s["id"] for s in body["data"]] == [s["id"] for s in made]  # by id, the other map's left out
    # each entry is the session as GET /v1/sessions/{id} reads it, counts included
    assert body["data"] == [client.get(f"/v1/sessions/{s['id']}").json() for s in made]
    assert body["data"][1]["frame_count"] == 6 and body["data"][1]["keyframe_count"] >= 1
    assert (body["data"][0]["aligned"], body["data"][1]["aligned"]) == (True, False)  # the first is the map frame

    page = client.get(f"/v1/maps/{m['id']}/sessions", params={"offset": 1, "limit": 1}).json()
    assert [s["id"] for s in page["data"]] == [made[1]["id"]] and page["count"] == 3
    past = client.get(f"/v1/maps/{m['id']}/sessions", params={"offset": 10}).json()
    assert past == {"data": [], "count": 3}
    assert client.get("/v1/maps/987654/sessions").status_code == 404
    for bad in ({"limit": 0}, {"limit": 1001}, {"offset": -1}):
        assert client.get(f"/v1/maps/{m['id']}/sessions", params=bad).status_code == 422, bad


def test_a_201_carries_the_location_of_what_it_made(client: TestClient, drive: Drive) -> None:
    r = client.post("/v1/maps", json={"name": "located"})
    assert r.status_code == 201
    assert r.headers["location"] == f"/v1/maps/{r.json()['id']}"
    assert client.get(r.headers["location"]).json() == r.json()

    s = client.post(f"/v1/maps/{r.json()['id']}/sessions", json={"vehicle_id": "v", "camera": drive.camera})
    assert s.status_code == 201
    assert s.headers["location"] == f"/v1/sessions/{s.json()['id']}"
    assert client.get(s.headers["location"]).json() == s.json()

    files, data = frames_form(drive, 0, 6)
    assert client.post(f"/v1/sessions/{s.json()['id']}/frames", files=files, data=data).status_code == 200
    bundle = client.get(f"/v1/maps/{r.json()['id']}/export").content
    imported = client.post(
        "/v1/maps/import", files={"bundle": ("m.zip", bundle, "application/zip")}, data={"name": "located copy"}
    )
    assert imported.status_code == 201, imported.text
    assert imported.headers["location"] == f"/v1/maps/{imported.json()['id']}" != r.headers["location"]
    assert client.get(imported.headers["location"]).json() == imported.json()
