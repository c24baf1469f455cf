"""Two vehicles upload into one map while two clients relocalize against it and /health is
polled, through a real uvicorn, on SQLite and Postgres: every request succeeds, /health stays
fast, and the counts and the index hold exactly what was acknowledged."""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np

from app.main import create_app
from tests.utils.service import Drive, frames_form, loopback_server, service_settings

BATCH = 8
HEALTH_P99_S = 0.5


def test_uploads_relocalizations_and_health_at_once(migrated_url, data_dir, pipeline, drive: Drive) -> None:  # type: ignore[no-untyped-def]
    # one lifespan only, uvicorn's: its services (index, worker) are the ones that serve
    app = create_app(service_settings(data_dir, migrated_url, worker=True, worker_poll_s=0.2), pipeline=pipeline)
    with loopback_server(app) as url, httpx.Client(base_url=url, timeout=120) as http:
        services = app.state.services
        m = http.post("/v1/maps", json={"name": "busy"}).json()
        seed = http.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "seed", "camera": drive.camera}).json()
        files, data = frames_form(drive, 0, BATCH)
        assert http.post(f"/v1/sessions/{seed['id']}/frames", files=files, data=data).status_code == 200
        failures: list[str] = []
        health_s: list[float] = []
        done = threading.Event()

        def vehicle(name: str) -> None:
            with httpx.Client(base_url=url, timeout=120) as c:
                sid = c.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": name, "camera": drive.camera}).json()[
                    "id"
                ]
                for start in range(0, len(drive.pngs), BATCH):
                    files, data = frames_form(drive, start, start + BATCH)
                    r = c.post(
                        f"/v1/sessions/{sid}/frames",
                        files=files,
                        data=data,
                        headers={"Idempotency-Key": f"{name}-{start}"},
                    )
                    if r.status_code != 200:
                        failures.append(f"upload {name} {start}: {r.status_code} {r.text[:200]}")

        def relocalizer(k: int) -> None:
            with httpx.Client(base_url=url, timeout=120) as c:
                i = k
                while not done.is_set():
                    png = drive.pngs[i % len(drive.pngs)]
                    r = c.post(f"/v1/maps/{m['id']}/relocalize", files={"image": ("q.png", png, "image/png")})
                    if r.status_code != 200:
                        failures.append(f"relocalize: {r.status_code} {r.text[:200]}")
                    i += 3

        def health() -> None:
            with httpx.Client(base_url=url, timeout=30) as c:
                while not done.is_set():
                    t0 = time.perf_counter()
                    r = c.get("/health")
                    health_s.append(time.perf_counter() - t0)
                    if r.status_code != 200:
                        failures.append(f"health: {r.status_code}")
                    time.sleep(0.05)

        vehicles = [threading.Thread(target=vehicle, args=(f"car-{i}",)) for i in range(2)]
        others = [threading.Thread(target=relocalizer, args=(k,)) for k in range(2)] + [threading.Thread(target=health)]
        for t in vehicles + others:
            t.start()
        for t in vehicles:
            t.join(300)
        done.set()
        for t in others:
            t.join(120)
        assert not failures, "\n".join(failures[:10])
        assert all("locked" not in f for f in failures)
        p99 = float(np.percentile(health_s, 99))
        assert len(health_s) > 10 and p99 <= HEALTH_P99_S, (len(health_s), p99)
        got = http.get(f"/v1/maps/{m['id']}").json()
        assert got["session_count"] == 3 and got["frame_count"] == BATCH + 2 * len(drive.pngs)  # no lost update
        kf = http.get(f"/v1/maps/{m['id']}/keyframes?limit=10000").json()
        assert kf["count"] == got["keyframe_count"] == len(kf["data"])
        index = services.index.index(m["id"])
        assert sorted(index.ids().tolist()) == sorted(k["id"] for k in kf["data"])


def test_a_relocalization_is_answered_while_an_upload_holds_the_pipeline(  # type: ignore[no-untyped-def]
    migrated_url, data_dir, pipeline, drive: Drive
) -> None:
    """Queries run in a lane of their own: while the lane of uploads is held, as an upload
    batch holds it for seconds, a relocalization through a real uvicorn is still answered and
    refined by the pair's geometry, and an upload still waits for its turn."""
    app = create_app(service_settings(data_dir, migrated_url, worker=False), pipeline=pipeline)
    with loopback_server(app) as url, httpx.Client(base_url=url, timeout=120) as http:
        m = http.post("/v1/maps", json={"name": "lanes"}).json()
        sid = http.post(f"/v1/maps/{m['id']}/sessions", json={"vehicle_id": "a", "camera": drive.camera}).json()["id"]
        files, data = frames_form(drive, 0, 16)
        assert http.post(f"/v1/sessions/{sid}/frames", files=files, data=data).status_code == 200
        upload: dict[str, int] = {}

        def second_batch() -> None:
            files, data = frames_form(drive, 16, 24)
            with httpx.Client(base_url=url, timeout=120) as c:
                upload["status"] = c.post(f"/v1/sessions/{sid}/frames", files=files, data=data).status_code

        with app.state.services.pipeline.inference():  # an upload batch in progress
            waiting = threading.Thread(target=second_batch)
            waiting.start()
            r = http.post(
                f"/v1/maps/{m['id']}/relocalize",
                files={"image": ("q.png", drive.pngs[9], "image/png")},
                timeout=30,
            )
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["refined"] and body["keyframe_id"] is not None, body
            time.sleep(0.5)
            assert waiting.is_alive() and "status" not in upload  # the upload waits for its lane
        waiting.join(120)
        assert upload.get("status") == 200
        assert http.get(f"/v1/maps/{m['id']}").json()["frame_count"] == 24
