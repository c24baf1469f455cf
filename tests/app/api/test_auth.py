"""API keys: every route with every kind of caller, on SQLite and Postgres; the keys CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.services import access
from tests.utils.service import Drive, frames_form

CALLERS = ("none", "bad", "admin", "vehicle_in", "vehicle_out")


@dataclass
class World:
    """Two maps; the vehicle key may use the first only. Ids of things in each."""

    client: TestClient
    keys: dict[str, str | None]
    maps: dict[str, int]  # "in", "out", "spare"
    sessions: dict[str, int]
    keyframes: dict[str, int]
    next_index: dict[str, int]
    png: bytes


@pytest.fixture
def world(make_client, drive: Drive) -> World:  # type: ignore[no-untyped-def]
    client = make_client(auth=True)
    services = client.app.state.services
    admin = access.create_key(services.sessions, role="admin", name="ops").key
    h = {"Authorization": f"Bearer {admin}"}
    maps, sessions, keyframes, next_index = {}, {}, {}, {}
    for name in ("in", "out", "spare"):
        m = client.post("/v1/maps", json={"name": f"map-{name}"}, headers=h)
        assert m.status_code == 201, m.text
        maps[name] = m.json()["id"]
    for name in ("in", "out"):
        s = client.post(f"/v1/maps/{maps[name]}/sessions", json={"vehicle_id": "v", "camera": drive.camera}, headers=h)
        sessions[name] = s.json()["id"]
        files, data = frames_form(drive, 0, 8)
        r = client.post(f"/v1/sessions/{sessions[name]}/frames", files=files, data=data, headers=h)
        assert r.status_code == 200, r.text
        keyframes[name] = next(f["keyframe_id"] for f in r.json()["frames"] if f["keyframe_id"] is not None)
        next_index[name] = 8
    vehicle = access.create_key(services.sessions, role="vehicle", map_ids=[maps["in"]], name="car-1").key
    bad = vehicle[:-4] + ("AAAA" if not vehicle.endswith("AAAA") else "BBBB")  # a well-formed, unknown key
    keys = {"none": None, "bad": bad, "admin": admin, "vehicle_in": vehicle, "vehicle_out": vehicle}
    return World(client, keys, maps, sessions, keyframes, next_index, drive.pngs[3])


def _call(w: World, caller: str, route: str, drive: Drive) -> Any:
    """Make one request as ``caller``; the vehicle_out caller aims at the map it may not use."""
    side = "out" if caller == "vehicle_out" else "in"
    key = w.keys[caller]
    headers = {} if key is None else {"Authorization": f"Bearer {key}"}
    m, s, k = w.maps[side], w.sessions[side], w.keyframes[side]
    c = w.client
    image = {"image": ("q.png", w.png, "image/png")}
    if route == "health":
        return c.get("/health", headers=headers)
    if route == "create_map":
        return c.post("/v1/maps", json={"name": f"new-{caller}"}, headers=headers)
    if route == "list_maps":
        return c.get("/v1/maps", headers=headers)
    if route == "get_map":
        return c.get(f"/v1/maps/{m}", headers=headers)
    if route == "delete_map":
        target = w.maps["spare"] if caller == "admin" else m
        return c.delete(f"/v1/maps/{target}", headers=headers)
    if route == "keyframes":
        return c.get(f"/v1/maps/{m}/keyframes", headers=headers)
    if route == "graph":
        return c.get(f"/v1/maps/{m}/graph", headers=headers)
    if route == "merge":
        return c.post(f"/v1/maps/{m}/merge", json={"source_map_id": m}, headers=headers)
    if route == "create_session":
        return c.post(f"/v1/maps/{m}/sessions", json={"vehicle_id": "x", "camera": drive.camera}, headers=headers)
    if route == "get_session":
        return c.get(f"/v1/sessions/{s}", headers=headers)
    if route == "list_sessions":
        return c.get(f"/v1/maps/{m}/sessions", headers=headers)
    if route == "trajectory":
        return c.get(f"/v1/sessions/{s}/trajectory", headers=headers)
    if route == "upload":
        start = w.next_index[side]
        files, data = frames_form(drive, start, start + 2)
        body = json.loads(data["meta"])
        r = c.post(f"/v1/sessions/{s}/frames", files=files, data={"meta": json.dumps(body)}, headers=headers)
        if r.status_code == 200:
            w.next_index[side] = start + 2
        return r
    if route == "keyframe_image":
        return c.get(f"/v1/keyframes/{k}/image", headers=headers)
    if route == "relocalize":
        return c.post(f"/v1/maps/{m}/relocalize", files=image, headers=headers)
    if route == "export":
        return c.get(f"/v1/maps/{m}/export?format=kitti", headers=headers)
    if route == "import":
        return c.post("/v1/maps/import", files={"bundle": ("b.zip", b"not a zip", "application/zip")}, headers=headers)
    raise AssertionError(route)


# expected status per route: (admin, vehicle on its map, vehicle on another map); no key / a bad
# key always get 401, except /health. The admin's merge of a map into itself and import of a
# non-zip get past authorization to the 422 of their own checks.
EXPECTED = {
    "health": (200, 200, 200),
    "create_map": (201, 403, 403),
    "list_maps": (200, 200, 200),
    "get_map": (200, 200, 404),
    "delete_map": (204, 403, 404),
    "keyframes": (200, 200, 404),
    "graph": (200, 200, 404),
    "merge": (422, 403, 404),
    "create_session": (201, 201, 404),
    "get_session": (200, 200, 404),
    "list_sessions": (200, 200, 404),
    "trajectory": (200, 200, 404),
    "upload": (200, 200, 404),
    "keyframe_image": (200, 200, 404),
    "relocalize": (200, 200, 404),
    "export": (200, 200, 404),
    "import": (422, 403, 403),
}


# the operation of each route in the OpenAPI document
OPERATIONS = {
    "health": ("get", "/health"),
    "create_map": ("post", "/v1/maps"),
    "list_maps": ("get", "/v1/maps"),
    "get_map": ("get", "/v1/maps/{map_id}"),
    "delete_map": ("delete", "/v1/maps/{map_id}"),
    "keyframes": ("get", "/v1/maps/{map_id}/keyframes"),
    "graph": ("get", "/v1/maps/{map_id}/graph"),
    "merge": ("post", "/v1/maps/{map_id}/merge"),
    "create_session": ("post", "/v1/maps/{map_id}/sessions"),
    "get_session": ("get", "/v1/sessions/{session_id}"),
    "list_sessions": ("get", "/v1/maps/{map_id}/sessions"),
    "trajectory": ("get", "/v1/sessions/{session_id}/trajectory"),
    "upload": ("post", "/v1/sessions/{session_id}/frames"),
    "keyframe_image": ("get", "/v1/keyframes/{keyframe_id}/image"),
    "relocalize": ("post", "/v1/maps/{map_id}/relocalize"),
    "export": ("get", "/v1/maps/{map_id}/export"),
    "import": ("post", "/v1/maps/import"),
}


def test_every_route_with_every_caller(world: World, drive: Drive) -> None:
    # every /v1 route of the app is in the table, so a new route cannot skip it
    schema = world.client.get("/openapi.json").json()
    operations = {(verb, path) for path, item in schema["paths"].items() if path.startswith("/v1") for verb in item}
    assert operations == {op for op in OPERATIONS.values() if op[1].startswith("/v1")}, sorted(operations)
    assert set(OPERATIONS) == set(EXPECTED)
    failures = []
    for route, (admin, vin, vout) in EXPECTED.items():
        for caller in CALLERS:
            want = {"admin": admin, "vehicle_in": vin, "vehicle_out": vout}.get(
                caller, 200 if route == "health" else 401
            )
            r = _call(world, caller, route, drive)
            if r.status_code != want:
                failures.append(f"{route} as {caller}: {r.status_code} (wanted {want}) {r.text[:120]}")
                continue
            verb, path = OPERATIONS[route]
            if str(want) not in schema["paths"][path][verb]["responses"]:  # what a caller gets is documented
                failures.append(f"{route} as {caller}: {want} is not among the responses of {verb} {path}")
            if want == 401:
                assert r.headers.get("WWW-Authenticate", "").startswith("Bearer")
                assert r.json()["code"] == "unauthenticated"
            if want in (403, 404):
                assert r.json()["code"] in ("forbidden", "not_found")
    assert not failures, "\n".join(failures)


def test_a_vehicle_sees_only_its_maps_and_a_revoked_key_is_refused(world: World) -> None:
    c = world.client
    listed = c.get("/v1/maps", headers={"Authorization": f"Bearer {world.keys['vehicle_in']}"}).json()
    assert [m["id"] for m in listed["data"]] == [world.maps["in"]] and listed["count"] == 1
    everything = c.get("/v1/maps", headers={"Authorization": f"Bearer {world.keys['admin']}"}).json()
    assert everything["count"] == 3
    # the 404 for another map reads exactly like the one for a map that does not exist
    out = c.get(f"/v1/maps/{world.maps['out']}", headers={"Authorization": f"Bearer {world.keys['vehicle_in']}"})
    gone = c.get("/v1/maps/987654", headers={"Authorization": f"Bearer {world.keys['vehicle_in']}"})
    assert out.status_code == gone.status_code == 404
    assert out.json()["detail"].replace(str(world.maps["out"]), "N") == gone.json()["detail"].replace("987654", "N")

    services = c.app.state.services
    record = next(k for k in access.list_keys(services.sessions) if k.role == "vehicle")
    access.revoke_key(services.sessions, key_id=record.id)
    r = c.get(f"/v1/maps/{world.maps['in']}", headers={"Authorization": f"Bearer {world.keys['vehicle_in']}"})
    assert r.status_code == 401
    malformed = c.get("/v1/maps", headers={"Authorization": "Bearer not-a-key"})
    assert malformed.status_code == 401 and malformed.json()["detail"] == "the API key is not valid"


def test_keys_are_stored_hashed_and_shown_by_prefix(world: World) -> None:
    services = world.client.app.state.services
    admin = world.keys["admin"]
    assert admin is not None
    for record in access.list_keys(services.sessions):
        assert record.key_sha256 != admin and admin not in repr(record)
        assert len(record.key_sha256) == 64
    assert any(admin.startswith(f"atdn_{r.prefix}_") for r in access.list_keys(services.sessions))


def test_keys_cli(tmp_path: Path) -> None:
    env = {**os.environ, "ATDN_DATA_DIR": str(tmp_path / "data")}
    env.pop("ATDN_DATABASE_URL", None)

    def atdn(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "app.cli", *args], env=env, capture_output=True, text=True)

    made = atdn("keys", "create", "--role", "admin", "--name", "ops")
    assert made.returncode == 0, made.stderr
    key = made.stdout.strip().splitlines()[-1]
    assert key.startswith("atdn_") and len(key) == 57
    listed = atdn("keys", "list")
    assert listed.returncode == 0 and "admin" in listed.stdout and "active" in listed.stdout
    assert key not in listed.stdout and key[:13] in listed.stdout  # the prefix, never the key
    no_map = atdn("keys", "create", "--role", "vehicle")
    assert no_map.returncode == 1 and "needs at least one map" in no_map.stderr
    missing = atdn("keys", "create", "--role", "vehicle", "--map", "42")
    assert missing.returncode == 1 and "map 42 does not exist" in missing.stderr
    key_id = listed.stdout.split()[0]
    revoked = atdn("keys", "revoke", key_id)
    assert revoked.returncode == 0 and "revoked" in revoked.stdout
