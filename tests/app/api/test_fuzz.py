"""schemathesis over every operation of the real service: no input may make it answer 5xx.

A real uvicorn on a loopback port, the real database (SQLite and Postgres), API keys on (an
admin key on every request, so that the fuzzer reaches past authentication), and a map with a
session and keyframes in it. The `st` CLI runs against it, bounded in examples and time so that
it fits CI; its report is the failure message.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx

from app.main import create_app
from app.services import access
from tests.utils.service import Drive, frames_form, loopback_server, service_settings

ST = Path(sys.executable).with_name("st")


def test_no_input_gets_a_server_error(migrated_url, data_dir, pipeline, drive: Drive, tmp_path) -> None:  # type: ignore[no-untyped-def]
    app = create_app(service_settings(data_dir, migrated_url, auth=True), pipeline=pipeline)
    with loopback_server(app) as url, httpx.Client(base_url=url, timeout=120) as client:  # one lifespan only
        key = access.create_key(app.state.services.sessions, role="admin").key
        h = {"Authorization": f"Bearer {key}"}
        m = client.post("/v1/maps", json={"name": "fuzzed"}, headers=h).json()
        s = client.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "v", "camera": drive.camera}, headers=h)
        files, data = frames_form(drive, 0, 8)
        assert (
            client.post(f"/v1/sessions/{s.json()['id']}/frames", files=files, data=data, headers=h).status_code == 200
        )
        run = subprocess.run(
            [
                str(ST),
                "run",
                f"{url}/openapi.json",
                "--checks",
                "not_a_server_error",
                "--max-examples",
                "25",
                "--seed",
                "20261215",
                "--workers",
                "1",
                "--request-timeout",
                "60",
                "-H",
                f"Authorization: Bearer {key}",
            ],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=tmp_path,  # schemathesis keeps its cache in the working directory: not in the checkout
        )
    report = run.stdout[-6000:]
    assert run.returncode == 0, report
    operations = sum(len(item) for item in app.openapi()["paths"].values())
    assert f"Tested: {operations}" in report  # every operation was reached


def test_ids_past_int64_are_404_and_absurd_offsets_422(client) -> None:  # type: ignore[no-untyped-def]
    """What schemathesis found once: ids and offsets the database driver cannot even bind."""
    for bad in (2**63, 195949007143479508992, -1):
        for path in (
            f"/v1/maps/{bad}",
            f"/v1/maps/{bad}/keyframes",
            f"/v1/maps/{bad}/graph",
            f"/v1/maps/{bad}/export?format=kitti",
            f"/v1/sessions/{bad}",
            f"/v1/sessions/{bad}/trajectory",
            f"/v1/keyframes/{bad}/image",
        ):
            r = client.get(path)
            assert r.status_code == 404 and r.json()["code"] == "not_found", (path, r.status_code, r.text)
        r = client.post(f"/v1/maps/{bad}/sessions", json={"vehicle_id": "v", "camera": _CAMERA})
        assert r.status_code == 404, r.text
        assert client.delete(f"/v1/maps/{bad}").status_code == 404
    for path in ("/v1/maps?offset=104235539390741532901376", "/v1/maps/1/keyframes?offset=104235539390741532901376"):
        r = client.get(path)
        assert r.status_code in (404, 422) and "detail" in r.json(), (path, r.text)


_CAMERA = {"fx": 240.0, "fy": 240.0, "cx": 208.0, "cy": 64.0, "width": 416, "height": 128}


def test_errors_keep_the_api_shape_and_their_headers(make_client, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from fastapi.testclient import TestClient

    from app.services import maps

    client = make_client(max_upload_mb=1)
    # a chunked body (no Content-Length) over the limit is cut off as it streams: 413, not 400
    chunks = (b"x" * 65536 for _ in range(40))
    r = client.post(
        "/v1/sessions/1/frames", content=chunks, headers={"content-type": "multipart/form-data; boundary=b"}
    )
    assert r.status_code == 413 and r.json()["code"] == "payload_too_large", r.text
    # a method the route does not have: 405 with its Allow header
    r = client.put("/v1/maps")
    assert r.status_code == 405 and r.headers.get("allow") and r.json()["code"] == "http_error"
    # a bug is a JSON 500, not text/plain, and says nothing of its insides
    quiet = TestClient(client.app, raise_server_exceptions=False)

    def broken(*args: object, **kwargs: object) -> int:
        raise RuntimeError("secret internals")

    monkeypatch.setattr(maps, "count_maps", broken)
    r = quiet.get("/health")
    assert r.status_code == 500 and r.headers["content-type"].startswith("application/json")
    assert r.json() == {"detail": "internal error; the service logged it", "code": "internal_error"}
